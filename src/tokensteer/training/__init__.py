"""The training pipeline of the embedded policy (the checkpoint shipped in
`tokensteer_policy/embedded/`): scripted demonstrations -> a tiny π0-FAST -> closed-loop evaluation.

`collect` writes a LeRobotDataset from the sim's scripted experts (with perturbations),
`train` fits the FAST tokenizer and trains LeRobot's `PI0FastPytorch` at a tiny size,
`evaluate` runs the trained policy in the sim through the policy service's own `PolicyEngine`
(the same backend, steering decoder and codec a real checkpoint uses), `diagnose` predicts
steerability. The root package may import both the sim and the policy packages.
"""

# First, before any module of this package can import mujoco (collect, eval, diagnose and their
# worker processes render): importing tokensteer_sim chooses MuJoCo's GL backend (tokensteer_sim/gl.py).
import tokensteer_sim  # noqa: F401, E402
