"""MuJoCo's GL backend, whatever the import order and environment: it renders, or says why at once.

Each case runs in a fresh interpreter (MuJoCo reads `MUJOCO_GL` once per process) with a deadline,
so a backend that hangs fails the test instead of hanging the suite.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest

from tokensteer_sim.gl import OFFSCREEN, loaded_backend

RENDER = """
from tokensteer_sim.errors import RenderError
from tokensteer_sim.env import SimEnv
try:
    with SimEnv("block_bowl", 16, 16) as env:
        env.reset(0)
        print("rendered", env.frame().exterior.shape, flush=True)
except RenderError as exc:
    print("RenderError:", exc, flush=True)
"""


def _python(code: str, *, unset=("MUJOCO_GL", "PYOPENGL_PLATFORM"), timeout: float = 120.0, **env: str) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k not in unset and k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env={**environ, **env}, capture_output=True,
                          text=True, timeout=timeout)


def test_this_test_process_renders_offscreen() -> None:
    """The suite's conftest chose the backend before the kinematics fixtures imported mujoco."""
    import mujoco  # noqa: F401

    assert loaded_backend() in OFFSCREEN


@pytest.mark.parametrize("first", ["import tokensteer_sim", "import tokensteer.training"])  # the in-process renderers
def test_renders_without_mujoco_gl_when_tokensteer_is_imported_first(first: str) -> None:
    out = _python(f"{first}\nimport mujoco\n{RENDER}")
    assert "rendered (16, 16, 3)" in out.stdout, out.stdout + out.stderr


def test_mujoco_imported_first_gives_a_typed_error_not_a_fatal_one() -> None:
    """The found defect: `import mujoco` before tokensteer_sim with MUJOCO_GL unset used to raise
    FatalError deep inside the episode start (or hang); now the renderer refuses with a RenderError
    that says what to do."""
    out = _python(f"import mujoco\n{RENDER}")
    assert "RenderError:" in out.stdout and "MUJOCO_GL=egl" in out.stdout, out.stdout + out.stderr
    assert "FatalError" not in out.stdout + out.stderr


def test_explicit_mujoco_gl_wins() -> None:
    out = _python("import tokensteer_sim, mujoco\nfrom tokensteer_sim.gl import loaded_backend\nprint(loaded_backend())",
                  MUJOCO_GL="glfw")
    assert out.stdout.strip() == "glfw", out.stderr


def test_a_sim_that_cannot_render_exits_non_zero_with_one_clear_line(tmp_path) -> None:
    """GLFW without a display cannot render: the sim service exits before it goes alive."""
    env = {"TOKENSTEER_NAMESPACE": "gltest", "TOKENSTEER_ZENOH__LISTEN": '["tcp/127.0.0.1:0"]', "MUJOCO_GL": "glfw"}
    environ = {k: v for k, v in os.environ.items() if k not in ("PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-m", "tokensteer_sim"], env={**environ, **env}, capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 3
    lines = [line for line in out.stderr.splitlines() if line.startswith("tokensteer_sim: cannot start:")]
    assert len(lines) == 1 and "'glfw'" in lines[0] and "MUJOCO_GL=egl" in lines[0], out.stderr
    assert '"msg": "started"' not in out.stderr  # it never declared itself alive


def test_a_renderer_that_hangs_fails_the_probe_within_its_deadline(monkeypatch) -> None:
    """A GL backend that never returns (seen: Renderer.__init__ stuck forever) cannot hang the sim's start."""
    from tokensteer_sim import gl
    from tokensteer_sim.errors import RenderError

    monkeypatch.setattr(gl, "make_renderer", lambda *args: time.sleep(30))
    started = time.monotonic()
    with pytest.raises(RenderError, match="did not finish within 1 s"):
        gl.probe(timeout_s=1.0)
    assert time.monotonic() - started < 5
