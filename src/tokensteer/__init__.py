"""tokensteer: launcher and command line."""

# First, before any module of this package can import mujoco (collect, eval, demo and their worker
# processes do): importing tokensteer_sim chooses MuJoCo's GL backend (tokensteer_sim/gl.py).
import tokensteer_sim  # noqa: F401, E402
