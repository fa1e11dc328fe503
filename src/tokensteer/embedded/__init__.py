"""The embedded default policy: scripted demonstrations -> a tiny π0-FAST -> closed-loop evaluation.

`collect` writes a LeRobotDataset from the sim's scripted experts (with perturbations),
`train` fits the FAST tokenizer and trains LeRobot's `PI0FastPytorch` at a tiny size,
`evaluate` runs the trained policy in the sim through the same backend and steering decoder
a real checkpoint uses. The root package may import both the sim and the policy packages.
"""
