"""tokensteer: launcher, client and command line.

Importing it imports no service package: `tokensteer status` and the launcher stay light. The
modules that render in this process (the training pipeline) choose MuJoCo's GL backend first
(`tokensteer/training/__init__.py`).
"""
