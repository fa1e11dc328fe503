"""`tokensteer convert openpi` on openpi's own tiny checkpoint, then a steered demo episode over Zenoh.

Real processes throughout: the CLI converts the fixture (with the project's stand-in tokenizers,
the only ones available here), and `tokensteer demo --policy DIR` starts the router and the four
services exactly as `tokensteer up --policy DIR` does, runs one block_bowl episode on the sim's
clock and steers its first second. A random tiny model is not expected to do the task: the test
asks that the converted model is served in openpi's layout, that steering tokens are injected and
that its chunks are executed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tokensteer_proto.settings import startup_timeout_s

pytest.importorskip("tokensteer_policy")
pytestmark = [pytest.mark.e2e, pytest.mark.timeout(startup_timeout_s() + 900)]

FIXTURE = Path(os.environ.get("TOKENSTEER_OPENPI_FIXTURE") or
               Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "openpi_pi0fast_tiny")


def _tokensteer(*args: str, env: dict | None = None, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tokensteer", *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def test_converted_openpi_checkpoint_is_served_and_steered_end_to_end(tmp_path):
    if not (FIXTURE / "params").is_dir():
        pytest.skip(f"openpi reference fixture not found at {FIXTURE}")
    dst = tmp_path / "pi0fast_tiny"
    conv = _tokensteer("convert", "openpi", str(FIXTURE), str(dst), "--standin-tokenizers")
    assert conv.returncode == 0, conv.stderr[-3000:]
    report = json.loads(conv.stdout)
    assert report["loaded_strictly"] and report["tensors"] == 44

    again = _tokensteer("convert", "openpi", str(FIXTURE), str(dst))  # refuses to overwrite, writes nothing
    assert again.returncode == 2 and "already exists" in again.stderr

    out = tmp_path / "demo"
    demo = _tokensteer("demo", "--policy", str(dst), "--fast", "--max-steps", "32", "--direction", "left",
                       "--window-width", "2", "--out", str(out), timeout=startup_timeout_s() + 800,
                       env={"TOKENSTEER_STATE_DIR": str(tmp_path / "state")})
    assert demo.returncode == 0, (demo.stdout[-3000:], demo.stderr[-3000:])
    summary = json.loads((out / "summary.json").read_text())
    assert str(dst.resolve()) in summary["model"]
    assert summary["steered_chunks"] >= 1 and summary["tokens_injected"] >= 2  # steering tokens forced
    assert summary["chunks"] and summary["chunks"] >= 2  # the sim executed the converted model's chunks
    assert summary["end"] in ("timeout", "success")
