"""The view: a service that joins a deployment over Zenoh and shows it live in rerun.

It only listens (robot state, scene, cameras, intent, decode traces, episode events), so it can
join any deployment — local processes, containers, a real robot — given the router and the
namespace. Each episode becomes one rerun recording, streamed to a native viewer or to the web
viewer (`hub.py`) and, with `save_dir`, to `<save_dir>/<episode_id>.rrd`. It announces itself
like every service (`alive/view/<instance>`), so `tokensteer status` lists it.
"""

from __future__ import annotations

import re

import rerun as rr
from tokensteer_proto.messages import (CameraFrames, DecodeTrace, DirectionIntent, EpisodeEvent, Message, RobotState,
                                      SceneState)
from tokensteer_proto.runtime import Inbox, Service

from .episode import EpisodeRecording, warm_up
from .hub import ViewerHub
from .settings import ViewSettings

_ENDS = ("success", "timeout", "stopped", "error")


class ViewService(Service):
    name = "view"
    settings: ViewSettings

    def __init__(self, settings: ViewSettings) -> None:
        super().__init__(settings)
        self.hub: ViewerHub | None = None
        self.current: EpisodeRecording | None = None
        self.episode_id: str | None = None
        self._past: set[str] = set()
        self.saved: list[str] = []
        """Paths of the .rrd files written so far."""
        self._events: Inbox[EpisodeEvent] | None = None

    # ----- lifecycle ------------------------------------------------------------------------
    def setup(self) -> None:
        kind = self.settings.resolved_viewer()
        if self.settings.viewer_url is None and kind != "none":
            self.hub = ViewerHub(kind, bind=self.settings.bind, grpc_port=self.settings.grpc_port,
                                 web_port=self.settings.web_port, memory_limit=self.settings.memory_limit).start()
            where = self.hub.web_url or f"a native viewer window (gRPC {self.hub.grpc_url})"
            print(f"[view] rerun: {where}", flush=True)
            self.log.info("viewer", extra={"kind": kind, "grpc": self.hub.grpc_url, "web": self.hub.web_url})
        if self.settings.save_dir is not None:
            self.settings.save_dir.mkdir(parents=True, exist_ok=True)
        warm_up()  # before the liveliness token: "alive" means ready to record
        k = self.keys
        # the path, the token stream and the events are kept whole (FIFO); images and the scene: newest wins
        self.subscribe(k.robot_state, RobotState, self.on_state, fifo=True)
        self.subscribe(k.policy_trace, DecodeTrace, self.on_trace, fifo=True)
        self._events = self.subscribe(k.sim_events, EpisodeEvent, self.on_event, fifo=True)
        self.subscribe(k.intent_direction, DirectionIntent, self.on_intent, fifo=True)
        self.subscribe(k.sim_scene, SceneState, self.on_scene)
        self.subscribe(k.sim_cameras, CameraFrames, self.on_cameras)

    def teardown(self) -> None:
        if self._events is not None:  # events that arrived before the stop (an episode's end) still go in
            for msg in self._events.drain():
                self.on_event(msg)
        self._close_current()
        if self.hub is not None:
            self.hub.close()

    # ----- recordings -----------------------------------------------------------------------
    def _sinks(self, episode_id: str) -> list[object]:
        sinks: list[object] = []
        url = self.settings.viewer_url or (self.hub.grpc_url if self.hub else None)
        if url is not None:
            sinks.append(rr.GrpcSink(url))
        if self.settings.save_dir is not None:
            path = self.settings.save_dir / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', episode_id)}.rrd"
            sinks.append(rr.FileSink(str(path)))
            self.saved.append(str(path))
        return sinks

    def _open(self, episode_id: str, title: str) -> None:
        self._close_current()
        if self.episode_id is not None:
            self._past.add(self.episode_id)
        self.episode_id = episode_id
        self.current = EpisodeRecording(f"{self.keys.namespace}-{episode_id}", title, self._sinks(episode_id))
        self.count("recordings")

    def _close_current(self) -> None:
        if self.current is not None:
            self.current.close()
            self.current = None

    def _ours(self, msg: Message) -> EpisodeRecording | None:
        """The recording a message belongs in. A message naming a new episode opens one (the view
        may join mid-episode); one naming no episode (idle state, intent) goes to the current one."""
        episode_id = getattr(msg, "episode_id", None)
        if episode_id is not None and episode_id != self.episode_id:
            if episode_id in self._past:  # late news of an episode already replaced
                self.count("late")
                return None
            self._open(episode_id, episode_id)
        return self.current

    # ----- handlers (service thread) --------------------------------------------------------
    def on_event(self, msg: EpisodeEvent) -> None:
        rec = self._ours(msg)
        if msg.kind == "started" and rec is not None:
            rec.rec.send_recording_name(f"{msg.task} seed {msg.seed} ({msg.episode_id})")
        if rec is not None:
            rec.event(msg)
            if msg.kind in _ENDS:
                rec.rec.flush(timeout_sec=5.0)  # the episode's file is complete once it has ended
                self.log.info("episode recorded", extra={"episode": msg.episode_id, "result": msg.kind,
                                                         "file": self.saved[-1] if self.settings.save_dir else None})

    def on_state(self, msg: RobotState) -> None:
        if (rec := self._ours(msg)) is not None:
            rec.state(msg)

    def on_scene(self, msg: SceneState) -> None:
        if (rec := self._ours(msg)) is not None:
            rec.scene(msg)

    def on_cameras(self, msg: CameraFrames) -> None:
        if (rec := self._ours(msg)) is not None:
            rec.cameras(msg)

    def on_trace(self, msg: DecodeTrace) -> None:
        if (rec := self._ours(msg)) is not None:
            rec.trace(msg)

    def on_intent(self, msg: DirectionIntent) -> None:
        if self.current is not None:
            self.current.intent(msg)


def main() -> int:
    """Entry point: `python -m tokensteer_view` (settings from TOKENSTEER_* env)."""
    return ViewService(ViewSettings()).run()
