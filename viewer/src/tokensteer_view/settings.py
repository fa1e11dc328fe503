"""Settings of the view (env `TOKENSTEER_<FIELD>`, e.g. `TOKENSTEER_VIEWER=web`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from tokensteer_proto.settings import ServiceSettings


class ViewSettings(ServiceSettings):
    """Where the view shows what it sees, and where it saves episodes."""

    viewer: Literal["auto", "native", "web", "none"] = "auto"
    """`native`: a rerun viewer window; `web`: serve the viewer to a browser (print its URL);
    `auto`: native where there is a display (DISPLAY / WAYLAND_DISPLAY), web otherwise (SSH);
    `none`: no live viewer (only `save_dir`)."""
    viewer_url: str | None = None
    """Send to a rerun viewer or proxy that is already running (`rerun+http://host:port/proxy`)
    instead of starting one; `viewer` is then ignored."""
    bind: str = "127.0.0.1"
    """Address the web viewer and its gRPC proxy listen on (`0.0.0.0` to reach it from elsewhere)."""
    grpc_port: int = Field(default=9876, ge=0, le=65535)
    """Port of the rerun gRPC proxy the episodes stream to."""
    web_port: int = Field(default=9090, ge=0, le=65535)
    """Port of the web viewer page."""
    save_dir: Path | None = None
    """Write each episode as `<save_dir>/<episode_id>.rrd` (replay with `rerun FILE`)."""
    memory_limit: str = "1GiB"
    """How much the proxy buffers for late browsers (rerun's `--server-memory-limit`)."""

    def resolved_viewer(self) -> str:
        """The viewer kind to start: `auto` decided by whether a display is there."""
        if self.viewer != "auto":
            return self.viewer
        return "native" if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") else "web"
