"""Loaded before every other conftest and test module of the suite.

Importing tokensteer_sim chooses MuJoCo's GL backend (`MUJOCO_GL`, see tokensteer_sim/gl.py)
before any test module or fixture imports `mujoco` (the kinematics tests do, directly), so the
suite renders with or without `MUJOCO_GL` in the environment. Torch gets one thread unless told
otherwise (on a small shared machine two threads made the suite ~4x slower).
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before anything imports torch

import tokensteer_sim  # noqa: F401, E402
