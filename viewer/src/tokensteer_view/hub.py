"""The rerun process that episodes stream to: a native viewer window, or a gRPC proxy that also
serves the web viewer to a browser (for SSH sessions and machines without a display)."""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from urllib.parse import quote

_PR_SET_PDEATHSIG = 1


class ViewerError(RuntimeError):
    """The rerun viewer or proxy did not start."""


def rerun_binary() -> Path:
    """The `rerun` executable that ships in the rerun-sdk wheel (its `rerun_cli` package)."""
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise ViewerError(f"the rerun viewer binary is missing at {path}; reinstall rerun-sdk")
    return path


def _die_with_parent() -> None:
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _accepts(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.2):
            return True
    except OSError:
        return False


class ViewerHub:
    """Starts `rerun` as a child process and says where to send to and where to look."""

    def __init__(self, kind: str, *, bind: str = "127.0.0.1", grpc_port: int = 9876, web_port: int = 9090,
                 memory_limit: str = "1GiB", log_path: Path | None = None) -> None:
        if kind not in ("native", "web"):
            raise ValueError(f"viewer kind must be native or web, not {kind!r}")
        self.kind, self.bind, self.grpc_port, self.web_port = kind, bind, grpc_port, web_port
        self.memory_limit = memory_limit
        self.log_path = log_path
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def host(self) -> str:
        return "127.0.0.1" if self.bind in ("0.0.0.0", "::") else self.bind

    @property
    def grpc_url(self) -> str:
        """Where recordings are sent (`rr.GrpcSink`)."""
        return f"rerun+http://{self.host}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str | None:
        """The page a browser opens (web viewer only); it connects to `grpc_url` by itself."""
        if self.kind != "web":
            return None
        return f"http://{self.host}:{self.web_port}/?url={quote(self.grpc_url, safe='')}"

    def start(self, timeout_s: float = 30.0) -> "ViewerHub":
        """Start rerun and wait until its gRPC port accepts connections (raises ViewerError)."""
        if _accepts(self.host, self.grpc_port):
            raise ViewerError(f"port {self.grpc_port} on {self.host} is taken (another viewer?); choose another grpc_port")
        args = [str(rerun_binary()), "--port", str(self.grpc_port), "--bind", self.bind,
                "--server-memory-limit", self.memory_limit, "--hide-welcome-screen"]
        if self.kind == "web":
            args += ["--serve-web", "--web-viewer-port", str(self.web_port)]
        log = open(self.log_path, "wb") if self.log_path else subprocess.DEVNULL
        env = {**os.environ, "RERUN_ANALYTICS": "false"}
        self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                     preexec_fn=_die_with_parent, start_new_session=True)
        deadline = time.monotonic() + timeout_s
        ports = [self.grpc_port] + ([self.web_port] if self.kind == "web" else [])
        while not all(_accepts(self.host, p) for p in ports):
            if self.proc.poll() is not None:
                raise ViewerError(f"rerun exited with code {self.proc.returncode}" +
                                  (f"; see {self.log_path}" if self.log_path else ""))
            if time.monotonic() > deadline:
                self.close()
                raise ViewerError(f"rerun did not listen on {ports} within {timeout_s:.0f} s")
            time.sleep(0.1)
        return self

    def close(self) -> None:
        """Stop rerun (a native window closes with it). Idempotent."""
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
