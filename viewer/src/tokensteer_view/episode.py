"""One episode as one rerun recording: what every message looks like in the viewer.

Entity paths name what they show (`cameras/exterior`, `world/tool/path`, `tokens/entropy`);
two timelines: `step` (the sim's control step) and `time` (the sender's wall clock). The live
viewer and an optional `.rrd` file get the same stream.
"""

from __future__ import annotations

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from tokensteer_proto.messages import CameraFrames, DecodeTrace, DirectionIntent, EpisodeEvent, RobotState, SceneState

ARROW_M_PER_MPS = 0.3
"""Length of the intent arrow per m/s of commanded speed (0.5 m/s -> 15 cm)."""
STEERED, FREE = (240, 120, 20), (40, 110, 230)
"""Colours of steered and free (policy-chosen) things: path segments, tokens."""
EYE, LOOK_AT = (-0.45, 1.05, 0.95), (0.5, 0.0, 0.1)
"""The 3D view's start pose: behind and left of the robot, above the table (base frame, m)."""
_EVENT_LEVEL = {"hold": "WARN", "error": "ERROR", "timeout": "WARN", "success": "INFO"}


def blueprint() -> rrb.Blueprint:
    """Cameras on the left, the 3D scene and the event log in the middle, tokens on the right."""
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(rrb.Spatial2DView(origin="cameras/exterior", name="exterior camera"),
                     rrb.Spatial2DView(origin="cameras/wrist", name="wrist camera")),
        rrb.Vertical(rrb.Spatial3DView(origin="world", name="scene, tool path, intent",
                                       eye_controls=rrb.EyeControls3D(position=EYE, look_target=LOOK_AT, eye_up=(0.0, 0.0, 1.0))),
                     rrb.TextLogView(origin="events", name="episode events"), row_shares=[3, 1]),
        rrb.Vertical(rrb.TextDocumentView(origin="tokens/stream", name="token stream"),
                     rrb.BarChartView(origin="tokens/entropy", name="entropy per position (nats)"),
                     rrb.BarChartView(origin="tokens/forced", name="forced positions"),
                     rrb.TimeSeriesView(origin="series", name="tokens a chunk, decode ms, intent speed")),
        column_shares=[2, 3, 2]), collapse_panels=True)


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(wxyz)[:, [1, 2, 3, 0]]


def _rotate_z(wxyz: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Each geom's local z axis scaled by `lengths`, in the world frame."""
    w, x, y, z = (wxyz[:, i] for i in range(4))
    axis = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    return axis * lengths[:, None]


def warm_up() -> None:
    """Pay rerun's first-use costs (blueprint machinery: seconds on a loaded CPU) before serving,
    so the first episode's recording opens at once instead of missing its first seconds."""
    rec = rr.RecordingStream("tokensteer", recording_id="warm-up")
    rec.send_blueprint(blueprint())
    rec.disconnect()


class EpisodeRecording:
    """A rerun recording for one episode."""

    def __init__(self, recording_id: str, title: str, sinks: list[object]) -> None:
        self.rec = rr.RecordingStream("tokensteer", recording_id=recording_id)
        if sinks:
            self.rec.set_sinks(*sinks)
        self.rec.send_recording_name(title)
        self.rec.send_blueprint(blueprint())
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.step = 0
        self.tool: np.ndarray | None = None
        self._path: list[tuple[np.ndarray, bool]] = []

    def _at(self, stamp: float, step: int | None = None) -> None:
        if step is not None:
            self.step = step
        self.rec.set_time("step", sequence=self.step)
        self.rec.set_time("time", timestamp=stamp)

    def state(self, msg: RobotState) -> None:
        """The tool and its path so far (steered stretches orange, the policy's own blue)."""
        self._at(msg.stamp, msg.step)
        self.tool = np.asarray(msg.ee_position)
        self._path.append((self.tool, msg.steered))
        strips, colours, start = [], [], 0
        for i in range(1, len(self._path) + 1):
            if i == len(self._path) or self._path[i][1] != self._path[start][1]:
                strips.append(np.array([p for p, _ in self._path[max(0, start - 1):i]]))
                colours.append(STEERED if self._path[start][1] else FREE)
                start = i
        self.rec.log("world/tool/path", rr.LineStrips3D(strips, colors=colours, radii=0.004))
        self.rec.log("world/tool", rr.Points3D([self.tool], radii=0.012, colors=[STEERED if msg.steered else FREE]))
        self.rec.log("series/progress", rr.Scalars(msg.progress))
        self.rec.log("series/steered_action", rr.Scalars(float(msg.steered)))

    def scene(self, msg: SceneState) -> None:
        """Every primitive geom at its pose, and the arm as a line through its link origins."""
        self._at(msg.stamp, msg.step)
        kinds = np.array(msg.kinds)
        colours = (np.asarray(msg.colors) * 255).astype(np.uint8)
        for kind in ("box", "sphere", "ellipsoid", "cylinder", "capsule"):
            sel = kinds == kind
            if not sel.any():
                continue
            pos, quat, size, col = msg.positions[sel], msg.quats[sel], msg.sizes[sel], colours[sel]
            if kind == "box":
                shape = rr.Boxes3D(centers=pos, half_sizes=size, quaternions=_xyzw(quat), colors=col, fill_mode="solid")
            elif kind == "sphere":
                shape = rr.Ellipsoids3D(centers=pos, half_sizes=np.repeat(size[:, :1], 3, axis=1), colors=col, fill_mode="solid")
            elif kind == "ellipsoid":
                shape = rr.Ellipsoids3D(centers=pos, half_sizes=size, quaternions=_xyzw(quat), colors=col, fill_mode="solid")
            elif kind == "cylinder":
                shape = rr.Cylinders3D(centers=pos, radii=size[:, 0], lengths=2 * size[:, 1], quaternions=_xyzw(quat),
                                       colors=col, fill_mode="solid")
            else:  # capsules start at their first cap's centre and extend along local +z
                shape = rr.Capsules3D(translations=pos - _rotate_z(quat, size[:, 1]), radii=size[:, 0], lengths=2 * size[:, 1],
                                      quaternions=_xyzw(quat), colors=col, fill_mode="solid")
            self.rec.log(f"world/objects/{kind}", shape)
        self.rec.log("world/robot", rr.LineStrips3D([msg.links], radii=0.025, colors=[(150, 150, 160)]))

    def cameras(self, msg: CameraFrames) -> None:
        self._at(msg.stamp, msg.step)
        self.rec.log("cameras/exterior", rr.Image(msg.exterior_image))
        self.rec.log("cameras/wrist", rr.Image(msg.wrist_image))

    def intent(self, msg: DirectionIntent) -> None:
        """The active intent as an arrow at the tool: direction, speed and source; cleared on release."""
        self._at(msg.stamp)
        if not msg.active:
            self.rec.log("world/intent", rr.Clear(recursive=False))
            self.rec.log("series/intent_speed", rr.Scalars(0.0))
            return
        label = f"{msg.direction or 'vector'} {msg.magnitude:.2f} m/s ({msg.source})"
        origin = self.tool if self.tool is not None else np.zeros(3)
        self.rec.log("world/intent", rr.Arrows3D(origins=[origin], vectors=[np.asarray(msg.vector) * msg.magnitude * ARROW_M_PER_MPS],
                                                 colors=[STEERED], radii=0.008, labels=[label], show_labels=True))
        self.rec.log("series/intent_speed", rr.Scalars(msg.magnitude))

    def trace(self, msg: DecodeTrace) -> None:
        """One chunk's token stream: ids (forced ones marked), entropy per position, counts, timing."""
        self._at(msg.stamp, msg.step)
        forced = np.asarray(msg.forced, dtype=bool)
        ids = " ".join(f"**[{i}]**" if f else str(i) for i, f in zip(msg.ids.tolist(), forced.tolist()))
        head = (f"chunk at step {msg.step}: {len(forced)} tokens, {int(forced.sum())} forced "
                f"(window b={msg.window_start}, w={msg.window_width}), {'valid' if msg.valid else 'INVALID: ' + (msg.reason or '')}, "
                f"decode {msg.total_ms:.0f} ms")
        self.rec.log("tokens/stream", rr.TextDocument(f"{head}\n\n{ids}\n\n**[id]** forced by steering, id: chosen by the policy",
                                                     media_type="text/markdown"))
        self.rec.log("tokens/entropy", rr.BarChart(np.asarray(msg.entropy_action, dtype=np.float64), color=FREE))
        self.rec.log("tokens/forced", rr.BarChart(forced.astype(np.float64), color=STEERED))
        self.rec.log("series/tokens_injected", rr.Scalars(float(forced.sum())))
        self.rec.log("series/tokens_decoded", rr.Scalars(float(len(forced))))
        self.rec.log("series/decode_ms", rr.Scalars(msg.total_ms))

    def event(self, msg: EpisodeEvent) -> None:
        self._at(msg.stamp, msg.step)
        detail = ", ".join(f"{k}={v}" for k, v in msg.detail.items() if k in (
            "reason", "success", "picked", "picked_direction", "progress", "chunks", "holds", "path_efficiency", "path"))
        text = f"{msg.kind} at step {msg.step}" + (f": {msg.instruction!r}" if msg.kind == "started" else "") + (f" ({detail})" if detail else "")
        self.rec.log("events", rr.TextLog(text, level=_EVENT_LEVEL.get(msg.kind, "INFO")))
        if msg.kind in ("success", "timeout", "stopped", "error"):
            self.rec.log("series/success", rr.Scalars(float(bool(msg.detail.get("success", False)))))

    def close(self) -> None:
        """Flush everything to the sinks (the .rrd file is complete after this)."""
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()
