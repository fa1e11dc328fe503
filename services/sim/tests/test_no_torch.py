"""The sim must not pull in torch (only the recorder's LeRobot writer may, lazily, when recording)."""

import subprocess
import sys


def test_sim_imports_without_torch() -> None:
    code = (
        "import sys; import tokensteer_sim.service, tokensteer_sim.env, tokensteer_sim.experts, tokensteer_sim.recorder; "
        "from tokensteer_sim.env import SimEnv; SimEnv('block_bowl', render=False).reset(0); "
        "assert 'torch' not in sys.modules and 'lerobot' not in sys.modules, 'torch or lerobot imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
