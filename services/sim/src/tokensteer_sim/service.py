"""The sim service: plays the DROID robot over Zenoh.

Each cycle it publishes an Observation, queries `policy/infer` for an ActionChunk with a deadline,
executes the first N actions open loop at 15 Hz, and repeats until success, timeout or stop. With
no valid fresh chunk (late, missing, invalid, or failing the action checks) the arm holds: zero
joint velocity, gripper as it was. A chunk is never executed twice and a late reply is dropped.
With `interrupt_on_steering`, a change of the steering command cuts the open-loop chunk short
(`interrupt.py`). For viewers it publishes the scene and both cameras at `view_hz` (`viewdata.py`).
The cameras render only what is read: the observation of each query, the recorder's frames, and
the view at its own rate; never the control steps in between.
"""

from __future__ import annotations

import collections
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tokensteer_proto import codec
from tokensteer_proto import robot
from tokensteer_proto.clock import SimClock
from tokensteer_proto.errors import DecodeError, SpecMismatchError, TokensteerError
from tokensteer_proto.messages import (ActionChunk, CameraFrames, EpisodeCommand, EpisodeEvent, Observation, PolicySpec,
                                       RobotState, SceneState, SimTime, SteeringRelease, SteeringTokens, UserGoal)
from tokensteer_proto.runtime import QueryError, Service

from .clock import LockstepSync, SimTimeSource
from .control import check_chunk
from .env import SimEnv
from .errors import EpisodeError, RenderError
from .gl import probe
from .interrupt import SteeringWatch
from .recorder import EpisodeRecorder, StepRecord, clean_incomplete
from .settings import SimSettings
from .tasks import make_task
from .viewdata import ViewSource

CONTROL_PERIOD = 1.0 / robot.CONTROL_HZ


@dataclass
class Pending:
    """The chunk request in flight."""

    token: int
    step: int
    sent: float
    deadline: float
    """Monotonic clock."""
    deadline_wall: float
    """The same deadline on the wall clock (reported in hold events)."""
    exterior: np.ndarray
    wrist: np.ndarray


@dataclass
class Episode:
    episode_id: str
    task: str
    seed: int
    instruction: str
    max_steps: int
    execute_steps: int
    recorder: EpisodeRecorder | None = None
    actions: collections.deque = field(default_factory=collections.deque)
    chunk: ActionChunk | None = None
    chunk_step: int = 0
    pending: Pending | None = None
    next_step_at: float = 0.0
    holding: bool = False
    holds: int = 0
    chunks: int = 0
    first_images: tuple[np.ndarray, np.ndarray] | None = None
    """The images the current chunk was computed from: the recorded observation of its first step."""
    interrupted: bool = False
    """The open-loop chunk was cut short for a steering change: run the next chunk as soon as it comes."""
    spec: PolicySpec | None = None
    """The policy's spec at the start: a chunk of another length or spec version is refused."""


class SimService(Service):
    name = "sim"
    clock_source = True
    settings: SimSettings

    def __init__(self, settings: SimSettings) -> None:
        super().__init__(settings)
        self.tick_hz = settings.tick_hz
        self.env: SimEnv | None = None
        self.episode: Episode | None = None
        self._replies: collections.deque[tuple[int, bytes | None, str | None]] = collections.deque(maxlen=64)
        self._token = 0
        self._episodes = 0
        self._watch = SteeringWatch()
        self._view = ViewSource(settings.view_size)
        self._next_view_at = 0.0
        self.sim_time = SimTimeSource(self.clock if isinstance(self.clock, SimClock) else None)
        self._sync = LockstepSync(self.keys, settings.clock_followers, settings.sync_timeout_s + 1.0,
                                  self.query, self.count, lambda line: self.log.warning(line))

    # ----- lifecycle ------------------------------------------------------------------------
    def setup(self) -> None:
        # a sim that cannot render must not accept episodes: check before the liveliness token goes up
        self.log.info("rendering works", extra=probe(self.settings.render_check_timeout_s))
        if self.settings.record:
            self.settings.record_root.mkdir(parents=True, exist_ok=True)
            removed = clean_incomplete(self.settings.record_root)
            if removed:
                self.log.warning("removed incomplete episodes", extra={"count": removed})
            import logging

            logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
            import lerobot.datasets.lerobot_dataset  # noqa: F401  (slow import, done before serving)
        self.serve(self.keys.sim_episode, EpisodeCommand, self.on_command)
        if self.settings.interrupt_on_steering:
            self.subscribe(self.keys.steering_tokens, SteeringTokens, self.on_steering_tokens, fifo=True)
            self.subscribe(self.keys.steering_release, SteeringRelease, self.on_steering_release, fifo=True)

    def teardown(self) -> None:
        if self.episode is not None:
            self._end("stopped", {"reason": "service stopping"})
        self._view.close()
        if self.env is not None:
            self.env.close()

    # ----- episode control ------------------------------------------------------------------
    def on_command(self, cmd: EpisodeCommand) -> EpisodeEvent:
        if cmd.action == "start":
            return self._start(cmd)
        if cmd.action == "stop":
            if self.episode is None:
                return self.message(EpisodeEvent, episode_id="none", kind="stopped", detail={"idle": True})
            return self._end("stopped", {"reason": "stop command"})
        # reset: end any episode and put the scene back to (task, seed) without running the loop
        task = cmd.task or (self.env.task.name if self.env else None)
        if task is None:
            raise EpisodeError("reset needs a task when no task has been loaded")
        _check_task(task, cmd)  # a bad command changes nothing: refused before the episode ends
        if self.episode is not None:
            self._end("stopped", {"reason": "reset command"})
        env = self._env_for(task)
        env.reset(cmd.seed, cmd.instruction, render=False)
        self._publish_state(None)
        self._publish_view(None)
        return self.message(EpisodeEvent, episode_id="none", kind="stopped", task=task, seed=cmd.seed,
                            instruction=env.instruction, detail={"reset": True})

    def _env_for(self, task: str, size: tuple[int, int] | None = None) -> SimEnv:
        """The scene of `task` rendering at `size` (default: the current size, else the settings')."""
        if size is None:
            size = (self.env.cameras.width, self.env.cameras.height) if self.env else self.settings.camera_size(None)
        current = self.env and (self.env.task.name, self.env.cameras.width, self.env.cameras.height)
        if current != (task, *size):
            self._view.close()
            if self.env is not None:
                self.env.close()
            self.env = None
            self.env = SimEnv(task, *size, render=True, shadows=self.settings.shadows)
        return self.env

    def _policy_spec(self) -> PolicySpec | None:
        """The policy's spec (None when none is served); refuses one that declares another action space."""
        timeout = self.settings.policy_spec_timeout_s
        if timeout <= 0:
            return None
        if self.settings.lockstep:  # sim time waits for the policy: a slow answer must not change the episode
            timeout = max(timeout, self.settings.lockstep_timeout_s)
        try:
            spec = self.query(self.keys.policy_spec, None, PolicySpec, timeout_s=timeout)
        except (QueryError, DecodeError) as exc:
            self.log.info("no policy spec to check", extra={"reason": str(exc)[:200]})
            return None
        robot.check_policy_spec(spec)
        return spec

    def _start(self, cmd: EpisodeCommand) -> EpisodeEvent:
        _check_task(cmd.task, cmd)  # TaskError / SpecMismatchError before anything changes: a bad
        spec = self._policy_spec()  # command must not end the episode that is running
        if self.episode is not None:
            self._end("stopped", {"reason": "a new episode was started"})
        width, height = self.settings.camera_size(spec)
        env = self._env_for(cmd.task, (width, height))
        env.reset(cmd.seed, cmd.instruction, render=False)  # TaskError (bad instruction) -> error reply, nothing starts
        self.sim_time.start_episode()
        self._episodes += 1
        episode_id = f"{cmd.task}-s{cmd.seed}-{int(time.time())}-{self._episodes}"[:64]
        recorder = None
        if self.settings.record:
            recorder = EpisodeRecorder(self.settings.record_root, episode_id, int(robot.CONTROL_HZ), width, height)
        limit = cmd.max_steps or self.settings.max_steps or env.task.max_steps  # the command, the deployment, the task
        self.episode = Episode(episode_id, cmd.task, cmd.seed, env.instruction, limit,
                               self.settings.execute_for(spec), recorder=recorder,
                               next_step_at=time.monotonic() + CONTROL_PERIOD, spec=spec)
        event = self._event("started", {**cmd.detail, **env.task.layout(), "width": width, "height": height,
                                        "execute_steps": self.episode.execute_steps, "max_steps": limit})
        self.publish(self.keys.sim_events, event)
        self._watch.reset()
        self._publish_state(self.episode)
        self._publish_view(self.episode)
        self._publish_clock(self.episode)
        return event

    def _event(self, kind: str, detail: dict[str, Any] | None = None) -> EpisodeEvent:
        ep = self.episode
        assert ep is not None and self.env is not None
        return self.message(EpisodeEvent, episode_id=ep.episode_id, kind=kind, task=ep.task, seed=ep.seed,
                            instruction=ep.instruction, step=self.env.step_count, detail=detail or {})

    def _end(self, kind: str, detail: dict[str, Any] | None = None) -> EpisodeEvent:
        ep = self.episode
        assert ep is not None and self.env is not None
        info = {k: v for k, v in self.env.info().items() if isinstance(v, (int, float, str, bool)) or v is None}
        detail = {**(detail or {}), **info, "success": self.env.success(), "progress": self.env.progress(),
                  "holds": ep.holds, "chunks": ep.chunks}
        event = self._event(kind, detail)
        self.publish(self.keys.sim_events, event)
        self.episode = None
        if ep.recorder is not None:
            try:
                path = ep.recorder.finish()
                if path is not None:
                    self.publish(self.keys.sim_events, self.message(
                        EpisodeEvent, episode_id=ep.episode_id, kind="recorded", task=ep.task, seed=ep.seed,
                        step=self.env.step_count, detail={"path": str(path)[:200], "frames": ep.recorder.frames}))
            except Exception as exc:
                ep.recorder.abort()
                self.log.exception("recording failed")
                self.publish(self.keys.sim_events, self.message(
                    EpisodeEvent, episode_id=ep.episode_id, kind="error", detail={"reason": f"recording failed: {exc}"[:200]}))
        return event

    # ----- interactive steering -------------------------------------------------------------
    def on_steering_tokens(self, msg: SteeringTokens) -> None:
        ep = self.episode
        if ep is not None and msg.episode_id in (None, ep.episode_id) and self._watch.tokens(msg):
            self._interrupt(ep, "steering")

    def on_steering_release(self, msg: SteeringRelease) -> None:
        ep = self.episode
        if ep is not None and msg.episode_id in (None, ep.episode_id) and self._watch.release(msg):
            self._interrupt(ep, "release")

    def _interrupt(self, ep: Episode, why: str) -> None:
        """Drop the rest of the open-loop chunk (and any request in flight: it predates the change)
        and ask for a chunk now; the policy has the new tokens, or the release, before this query."""
        ep.actions.clear()
        ep.chunk = None
        ep.pending = None  # its reply, if it comes, is stale
        ep.interrupted = True
        self.count(f"interrupts_{why}")
        self._request_chunk(ep)

    # ----- the robot loop -------------------------------------------------------------------
    def tick(self, now: float) -> None:
        if self.settings.view_hz > 0 and self.episode is not None and time.monotonic() >= self._next_view_at:
            self._publish_view(self.episode)
        ep = self.episode
        if ep is None or self.env is None:
            return
        self._collect_replies(ep)
        mono = time.monotonic()
        if ep.pending is not None and mono > ep.pending.deadline:
            deadline_wall = ep.pending.deadline_wall
            ep.pending = None
            self._watchdog(ep, "no valid chunk by the deadline", deadline_wall)
        if not ep.actions and ep.pending is None and self.episode is ep:
            self._request_chunk(ep)
            return
        if self.settings.lockstep and not ep.actions:
            return  # lockstep: sim time stands still until the chunk is here
        if self.settings.real_time:
            if mono < ep.next_step_at:
                return
            ep.next_step_at = max(ep.next_step_at + CONTROL_PERIOD, mono - CONTROL_PERIOD)
            self._control_step(ep, ep.actions.popleft() if ep.actions else None)
        else:
            # as fast as possible: run the chunk's actions now; while waiting for a chunk, time stands still
            while ep.actions and self.episode is ep:
                self._control_step(ep, ep.actions.popleft())

    def _request_chunk(self, ep: Episode) -> None:
        env = self.env
        assert env is not None
        ext, wrist = env.cameras.both(env.physics.data)
        state = env.physics.arm_state()
        obs = self.message(Observation, episode_id=ep.episode_id, step=env.step_count, exterior_image=ext, wrist_image=wrist,
                           joint_position=state.q, gripper_position=state.gripper, instruction=ep.instruction)
        self._token += 1
        token = self._token
        sent = time.monotonic()
        ep.pending = Pending(token, env.step_count, sent, sent + self.settings.chunk_deadline_s,
                             time.time() + self.settings.chunk_deadline_s, ext, wrist)
        replies = self._replies

        def on_reply(reply: Any) -> None:  # zenoh thread: enqueue only (the service thread counts and logs)
            try:
                if reply.ok is not None:
                    replies.append((token, reply.ok.payload.to_bytes(), None))
                else:
                    replies.append((token, None, reply.err.payload.to_bytes().decode("utf-8", "replace")))
            except Exception as exc:  # a reply whose payload cannot be read: handled as an error reply
                replies.append((token, None, f"unreadable reply: {type(exc).__name__}: {exc}"[:200]))

        self.session.get(self.keys.policy_infer, on_reply, payload=codec.encode(obs), timeout=self.settings.chunk_deadline_s)
        self.count("queries")

    def _collect_replies(self, ep: Episode) -> None:
        while self._replies:
            token, payload, error = self._replies.popleft()
            pending = ep.pending
            if pending is None or token != pending.token or time.monotonic() > pending.deadline:
                self.count("stale_chunks")
                continue
            ep.pending = None
            try:
                if error is not None:
                    raise DecodeError(f"policy error reply: {error[:200]}")
                chunk = codec.decode(payload, ActionChunk)
                if chunk.episode_id != ep.episode_id or chunk.step != pending.step:
                    raise DecodeError(f"chunk answers {chunk.episode_id}@{chunk.step}, not {ep.episode_id}@{pending.step}")
                if not chunk.valid:
                    raise DecodeError(f"policy marked the chunk invalid: {chunk.reason}")
                if ep.spec is not None and (chunk.spec_version != ep.spec.spec_version or len(chunk.actions) != ep.spec.horizon):
                    raise SpecMismatchError(f"a {len(chunk.actions)}-step chunk for spec {chunk.spec_version}; the policy "
                                            f"announced {ep.spec.horizon} steps, spec {ep.spec.spec_version}")
                actions = check_chunk(chunk.actions)
            except TokensteerError as exc:
                self.count("invalid_chunks")
                self._watchdog(ep, str(exc))
                continue
            if ep.holding:
                self.publish(self.keys.sim_events, self._event("resumed", {"holds": ep.holds}))
            ep.holding = False
            ep.chunk, ep.chunk_step, ep.chunks = chunk, 0, ep.chunks + 1
            ep.actions = collections.deque(actions[: ep.execute_steps])
            ep.first_images = (pending.exterior, pending.wrist)
            if ep.interrupted:  # act at once instead of at the next slot of the 15 Hz schedule
                ep.interrupted = False
                ep.next_step_at = min(ep.next_step_at, time.monotonic())
            self.count("chunks")

    def _watchdog(self, ep: Episode, reason: str, deadline_wall: float | None = None) -> None:
        """No valid fresh chunk: hold the arm for one control period (never replay the last chunk)."""
        ep.actions.clear()
        ep.chunk = None
        ep.holds += 1
        self.count("holds")
        if not ep.holding:
            self.publish(self.keys.sim_events, self._event("hold", {
                "reason": reason[:200], "noticed_wall": time.time(),
                "deadline_wall": deadline_wall if deadline_wall is not None else time.time()}))
        ep.holding = True
        if self.settings.lockstep or not self.settings.real_time:
            self._control_step(ep, None)

    def _control_step(self, ep: Episode, action: np.ndarray | None) -> None:
        env = self.env
        assert env is not None
        before = env.physics.arm_state()
        hold = action is None
        if ep.recorder is not None:
            if ep.first_images is not None and not hold and ep.chunk_step == 0:
                ext, wrist = ep.first_images
            else:
                ext, wrist = env.cameras.both(env.physics.data)
            ep.first_images = None
        env.step(action, hold=hold, render=False)  # cameras render only when read: an observation, a recorded frame, the view
        self.sim_time.step()
        executed = np.r_[env.physics.last_velocity_cmd, env.physics.gripper_cmd]
        chunk = ep.chunk
        if ep.recorder is not None:
            ep.recorder.add(StepRecord(
                exterior=ext, wrist=wrist, q=before.q, gripper=before.gripper, qd=before.qd,
                ee_pose=np.r_[before.ee_pos, before.ee_quat], action=executed if hold else np.asarray(action), hold=hold,
                chunk_step=-1 if hold else ep.chunk_step, steered=bool(chunk and chunk.steered),
                window_start=chunk.window_start if chunk else 0, window_width=chunk.window_width if chunk else 0,
                direction=chunk.direction if chunk else None, progress=env.progress(),
            ), ep.instruction)
        if not hold:
            ep.chunk_step += 1
        self._publish_state(ep, holding=hold, chunk=None if hold else chunk)
        if self.settings.stop_on_success and env.success():
            self._publish_view(ep)  # the last frame
            self._end("success")
        elif env.step_count >= ep.max_steps:
            self._publish_view(ep)
            self._end("timeout")
        self._publish_clock(ep)  # after an end event: the followers see the episode end at its last instant

    def _publish_clock(self, ep: Episode) -> None:
        """After a step (or the start): the task's hint for a simulated user, then the new sim time;
        in lockstep, wait until every clock follower has caught up with it."""
        env = self.env
        assert env is not None
        hint = env.task.user_goal(env.physics)
        if hint is not None:
            goal, reason = hint
            self.publish(self.keys.user_goal, self.message(UserGoal, episode_id=ep.episode_id, step=env.step_count,
                                                           goal=goal, reason=reason[:512]))
        now = self.message(SimTime, time=self.sim_time.time, step=env.step_count, episode_id=ep.episode_id)
        self.publish(self.keys.clock, now)
        if self.settings.lockstep:
            self._sync(now)

    def _publish_state(self, ep: Episode | None, holding: bool = False, chunk: ActionChunk | None = None) -> None:
        """RobotState after a step; `chunk` is the chunk whose action was just executed."""
        env = self.env
        assert env is not None
        s = env.physics.arm_state()
        steered = bool(chunk is not None and chunk.steered)
        self.publish(self.keys.robot_state, self.message(
            RobotState, episode_id=ep.episode_id if ep else None, step=env.step_count, joint_position=s.q, joint_velocity=s.qd,
            gripper_position=s.gripper, ee_position=s.ee_pos, ee_quat=s.ee_quat, progress=env.progress(), holding=holding,
            steered=steered, direction=chunk.direction if steered else None))

    def _publish_view(self, ep: Episode | None) -> None:
        """The scene and both cameras for viewers (at `view_hz`; never for the policy)."""
        env = self.env
        if self.settings.view_hz <= 0 or env is None:
            return
        self._next_view_at = time.monotonic() + 1.0 / self.settings.view_hz
        episode_id = ep.episode_id if ep else None
        self.publish(self.keys.sim_scene, self.message(
            SceneState, episode_id=episode_id, step=env.step_count, task=env.task.name, **self._view.scene(env)))
        # the images are rendered only for a viewer that subscribes: rendered for nobody (no view, as
        # in a benchmark or an experiment) they took half the sim's CPU beside the policy's decode
        images = self._view.images(env) if self.watched(self.keys.sim_cameras) else None
        if images is None:
            self.count("view_images_unwatched")
        else:
            self.publish(self.keys.sim_cameras, self.message(
                CameraFrames, episode_id=episode_id, step=env.step_count, exterior_image=images[0], wrist_image=images[1]))


def _check_task(task: str, cmd: EpisodeCommand) -> None:
    """Raise TaskError for an unknown task or an instruction it does not accept, touching no scene."""
    make_task(task).choose_instruction(np.random.default_rng(cmd.seed), cmd.instruction)


def main() -> int:
    try:
        return SimService(SimSettings()).run()
    except RenderError as exc:  # one clear line, a non-zero exit, before anyone sees the sim alive
        print(f"tokensteer_sim: cannot start: {exc}", file=sys.stderr, flush=True)
        return 3
