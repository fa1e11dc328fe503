"""MuJoCo DROID simulation: the Panda + 2F-85 stand-in scene, the paper's tasks, experts and the robot loop."""

from .gl import select_backend as _select_backend

GL_BACKEND = _select_backend()
