"""The policy service: spec queries, inference queries with Token Steering, run-time control, traces.

One policy serves every robot of its namespace: the robot keys below are each robot's own
(`keys.every_robot`, the robot read from the key), and each robot has its own steering state
(`RobotSteering`): control, newest tokens, release, and on sim time its own clock.

- `keys.policy_spec` (queryable, bodiless): the PolicySpec; also published at start and whenever
  the engine changes (`swap_engine`).
- `keys.policy_infer` (queryable, per robot): Observation -> ActionChunk. Queries of different episodes
  (of any robots) are decoded together (`batching.py`, `batch_window_s`; 0: one at a time). The
  robot's newest SteeringTokens (a newer message supersedes older ones) are injected only if unexpired
  (now <= expires, on the service's clock: on sim time the robot's own), built for the
  current spec_version, for this episode (or for no particular episode), of the spec's shape and
  with ids in the FAST range, and not withdrawn by a later SteeringRelease (`keys.steering_release`);
  otherwise the decode is unsteered. Tokens stamped in the future (beyond `clock_skew_s`) or valid
  for longer than `steering_max_ttl_s` are refused on arrival.
- `keys.policy_control` (sub, per robot): SteeringControl toggles that robot's steering and sets its
  b, w and steering rule.
- `keys.policy_trace` (pub, per robot): a DecodeTrace of every decode, published on the next tick
  (<= 0.1 s) so that computing its statistics never delays the chunk.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from tokensteer_proto.clock import SimClock
from tokensteer_proto.keys import DEFAULT_ROBOT
from tokensteer_proto.messages import (MAX_TOKENS, ActionChunk, DecodeTrace, Observation, PolicySpec, SimTime,
                                      SteeringControl, SteeringRelease, SteeringRule, SteeringTokens)
from tokensteer_proto.errors import StaleError, TokensteerError
from tokensteer_proto.runtime import Pending, Service

from .batching import InferBatch
from .engine import PROMPT_FORMAT, Inference, PolicyEngine
from .settings import PolicySettings


MAX_ROBOTS = 256
"""Robots one policy keeps steering state for; keys of more are refused (counted), not remembered."""


class TooManyRobots(TokensteerError):
    """A robot beyond MAX_ROBOTS: its messages are counted and dropped, its queries answered invalid."""


@dataclass
class RobotSteering:
    """What the policy holds for one robot: its steering control and its newest tokens."""

    enabled: bool
    b: int
    w: int
    rule: SteeringRule
    tokens: SteeringTokens | None = None
    released_at: float = 0.0
    time: float = 0.0
    """On sim time: the robot's newest sim time seen (its clock, its observations)."""

    def saw(self, t: float) -> None:
        """The robot's sim time reached `t` (sim time only moves forward)."""
        self.time = max(self.time, t)


class PolicyService(Service):
    name = "policy"
    clock_upstream = ("kinematics",)
    tick_hz = 10.0
    settings: PolicySettings

    def __init__(self, settings: PolicySettings, engine: PolicyEngine | None = None) -> None:
        super().__init__(settings)
        self.engine = engine if engine is not None else PolicyEngine.from_settings(settings)
        self._robots: dict[str, RobotSteering] = {}
        self._traces: list[tuple[str, Observation, object, object, str]] = []
        self._next_engine: PolicyEngine | None = None
        self._episode_chunks: OrderedDict[str, int] = OrderedDict()
        """Chunks decoded so far for each recent episode: the engine samples only an episode's first chunks."""
        self._batches: list[InferBatch] = []
        """The batch decoding now (last) and those of engines swapped out, finishing their rows."""
        self._inflight: dict[int, tuple[Pending, str, Observation, SteeringTokens | None, PolicyEngine]] = {}
        self._next_key = 0
        self._control_in = self._steering_in = self._release_in = self._clocks_in = None  # inboxes, declared in setup()
        self._spec = self._make_spec()

    # ------------------------------------------------------------------ setup
    def setup(self) -> None:
        self.serve(self.keys.policy_spec, None, self.on_spec)
        every = self.keys.every_robot
        # a query that waited behind a slow decode is not decoded: the sim has given up on it by then.
        # On sim time nobody gives up (a lockstep sim waits for its answer), so none is stale.
        max_wait = None if self.settings.use_sim_time else self.settings.infer_max_wait_s
        if self.settings.batch_window_s > 0:
            self.serve(every.policy_infer, Observation, self.on_infer_batched, max_wait_s=max_wait, deferred=True, keyed=True)
        else:
            self.serve(every.policy_infer, Observation, self.on_infer, max_wait_s=max_wait, keyed=True)
        # polled (no handler) so that an inference always sees what arrived before it
        self._control_in = self.subscribe(every.policy_control, SteeringControl, fifo=True)
        self._steering_in = self.subscribe(every.steering_tokens, SteeringTokens, fifo=True)
        self._release_in = self.subscribe(every.steering_release, SteeringRelease, fifo=True)
        if isinstance(self.clock, SimClock):  # each robot's tokens are judged on that robot's sim time
            self._clocks_in = self.subscribe(every.clock, SimTime, fifo=True)
        self.publish(self.keys.policy_spec, self._spec)

    def tick(self, now: float) -> None:
        self._pump()
        self._flush_traces()

    def poll(self) -> None:
        self._step_batches()

    def teardown(self) -> None:
        for batch in self._batches:
            for key in batch.clear():
                self._fail(key, StaleError("the policy service is stopping"))
        self._flush_traces()

    def _flush_traces(self) -> None:
        """Publish the traces of past decodes (their statistics are computed here, after the reply)."""
        traces, self._traces = self._traces, []
        for robot, obs, r, c, version in traces:
            self.publish(self.keys.for_robot(robot).policy_trace, self._trace(obs, r, c, version))

    def _pump(self) -> None:
        if self._control_in is None or self._steering_in is None or self._release_in is None:
            return
        self._apply_engine()
        if self._clocks_in is not None:
            for robot, msg in self._robot_messages(self._clocks_in):
                self.robot(robot).saw(msg.time)
        for robot, msg in self._robot_messages(self._control_in):
            self.on_control(msg, robot)
        # tokens and releases in the order they were made, so a release drops only older tokens
        arrived = [*self._robot_messages(self._steering_in), *self._robot_messages(self._release_in)]
        for robot, msg in sorted(arrived, key=lambda rm: rm[1].stamp):
            (self.on_release if isinstance(msg, SteeringRelease) else self.on_steering)(msg, robot)

    def _robot_messages(self, inbox) -> list[tuple[str, object]]:
        """An inbox's new messages with the robot each is for (read from its key); a robot past
        MAX_ROBOTS is refused and counted."""
        out = []
        for key, msg in inbox.drain_keyed():
            robot = self.keys.robot_in(key)
            try:
                self.robot(robot)
            except TooManyRobots:
                self.count("robots_refused")
                continue
            out.append((robot, msg))
        return out

    def robot(self, robot: str = DEFAULT_ROBOT) -> RobotSteering:
        """A robot's steering state (made with the settings' control the first time it is heard;
        TooManyRobots past MAX_ROBOTS)."""
        state = self._robots.get(robot)
        if state is None:
            if len(self._robots) >= MAX_ROBOTS:
                raise TooManyRobots(f"the policy already serves {MAX_ROBOTS} robots; robot {robot!r} is refused")
            s = self.settings
            state = self._robots[robot] = RobotSteering(s.steering_enabled, s.window_start, s.window_width, s.steering_rule)
        return state

    def _now(self, robot: str) -> float:
        """The time a robot's steering is judged on: the service clock, or on sim time the robot's own."""
        return self.robot(robot).time if isinstance(self.clock, SimClock) else self.clock.now()

    def _make_spec(self) -> PolicySpec:
        e = self.engine
        return self.message(PolicySpec, spec_version=e.spec_version, horizon=e.horizon, action_dim=e.action_dim,
                            normalization=e.normalization, stats=e.stats, tokenizer_files=e.tokenizer_files,
                            prompt_format=PROMPT_FORMAT, image_size=e.image_size, execute_steps=e.execute_steps)

    def swap_engine(self, engine: PolicyEngine) -> None:
        """Serve another model (safe from any thread): applied on the service thread before the next
        inference, then the new spec is announced and steering built for the old one is dropped."""
        self._next_engine = engine
        self.wake()

    def _apply_engine(self) -> None:
        engine, self._next_engine = self._next_engine, None
        if engine is None:
            return
        self.engine = engine
        for state in self._robots.values():
            state.tokens = None
        self._spec = self._make_spec()
        self.publish(self.keys.policy_spec, self._spec)
        self.log.info("spec changed", extra={"spec_version": engine.spec_version})

    @property
    def steering(self) -> SteeringTokens | None:
        """The default robot's steering tokens a decode may use now (the newest accepted), None when none stand."""
        return self.robot().tokens

    def pending_traces(self) -> list[DecodeTrace]:
        """The traces of decodes not published yet (they go out on the next tick), oldest first."""
        return [self._trace(*entry[1:]) for entry in self._traces]

    # --------------------------------------------------------------- handlers
    def on_spec(self) -> PolicySpec:
        return self._spec

    def on_control(self, msg: SteeringControl, robot: str = DEFAULT_ROBOT) -> None:
        state = self.robot(robot)
        state.enabled, state.b, state.w, state.rule = msg.enabled, msg.window_start, msg.window_width, msg.rule
        self.log.info("steering control", extra={"robot": robot, "enabled": state.enabled, "b": state.b, "w": state.w,
                                                 "rule": state.rule.text()})

    def on_steering(self, msg: SteeringTokens, robot: str = DEFAULT_ROBOT) -> None:
        """Keep the robot's newest tokens; refuse (and count) any from the future or with an overlong life."""
        state = self.robot(robot)
        if msg.stamp <= state.released_at:
            self.count("steering_before_release")  # made before a release that already arrived
            return
        if msg.stamp > self._now(robot) + self.settings.clock_skew_s:  # the stamps are on the robot's clock
            self.count("steering_refused_future")
        elif msg.expires - msg.stamp > self.settings.steering_max_ttl_s:
            self.count("steering_refused_ttl")
        elif state.tokens is None or msg.stamp >= state.tokens.stamp:
            state.tokens = msg

    def on_release(self, msg: SteeringRelease, robot: str = DEFAULT_ROBOT) -> None:
        """The robot's intent ended: drop its tokens made before the release."""
        state = self.robot(robot)
        state.released_at = max(state.released_at, msg.stamp)
        if state.tokens is not None and state.tokens.stamp <= msg.stamp:
            state.tokens = None
            self.count("steering_released")

    def usable_steering(self, obs: Observation, now: float | None = None,
                        robot: str = DEFAULT_ROBOT) -> tuple[SteeringTokens | None, str]:
        """The steering tokens to inject for the robot's `obs`, or None and why not."""
        state = self.robot(robot)
        tok = state.tokens
        if not state.enabled:
            return None, "disabled"
        if tok is None:
            return None, "none"
        now = self._now(robot) if now is None else now
        if now > tok.expires:
            return None, "expired"
        if tok.spec_version != self.engine.spec_version:
            return None, "other_spec"
        if tok.episode_id is not None and tok.episode_id != obs.episode_id:
            return None, "other_episode"
        if tok.horizon != self.engine.horizon or tok.chunk.shape[1] != self.engine.action_dim or tok.ids.size == 0:
            return None, "bad_shape"
        if int(tok.ids.min()) < 0 or int(tok.ids.max()) >= self.engine.model.vocab.fast_size:
            return None, "bad_ids"
        return tok, "ok"

    def on_infer(self, obs: Observation, key: str | None = None) -> ActionChunk:
        """Decode one observation alone, now (`batch_window_s` = 0, and the tests); `key` the
        query's (whose robot it is; none: the default robot)."""
        robot = self._robot_of(key)
        try:
            tok, engine, request = self._request(obs, robot)
            inference = engine.run(request)
        except Exception as exc:  # a decode failure is an invalid chunk, never a crash
            return self._decode_failed(obs, exc)
        return self._reply(robot, obs, tok, engine, inference)

    def on_infer_batched(self, obs: Observation, pending: Pending, key: str | None = None) -> None:
        """Queue the observation's decode in the running batch; `poll` replies when it ends."""
        robot = self._robot_of(key)
        row, self._next_key = self._next_key, self._next_key + 1
        try:
            tok, engine, request = self._request(obs, robot)
            batch = self._batch_for(engine)
            old = batch.add(row, request, _episode(robot, obs), arrived=pending.arrived)
        except Exception as exc:  # a request the decoder refuses: an invalid chunk for this episode only
            pending.reply(self._decode_failed(obs, exc))
            return
        self._inflight[row] = (pending, robot, obs, tok, engine)
        if old is not None:
            self.count("superseded_queries")
            self._fail(old, StaleError("a newer observation of the episode came before this one was decoded"))
        self.wake()

    def _robot_of(self, key: str | None) -> str:
        """The robot a query's key is for (the default robot when called without one)."""
        return self.keys.robot_in(key) if key is not None else DEFAULT_ROBOT

    def _request(self, obs: Observation, robot: str = DEFAULT_ROBOT):
        """(steering used, engine, DecodeRequest) for a robot's observation, with the steering and
        control that arrived before it."""
        if isinstance(self.clock, SimClock):  # lockstep: the steering made for this instant is in first
            self.sync_upstream(self.message(SimTime, time=obs.stamp, step=obs.step, episode_id=obs.episode_id),
                               self.keys.for_robot(robot))
        self._pump()
        state = self.robot(robot)
        if isinstance(self.clock, SimClock):  # the observation was taken at the robot's now
            state.saw(obs.stamp)
        tok, why = self.usable_steering(obs, robot=robot)
        self.count(f"steering_{why}")
        ids = tok.ids.tolist() if tok is not None else []
        b, w = (state.b, state.w) if tok is not None else (0, 0)
        episode = _episode(robot, obs)
        n = self._episode_chunks.pop(episode, 0)
        self._episode_chunks[episode] = n + 1
        while len(self._episode_chunks) > 1024:
            self._episode_chunks.popitem(last=False)
        return tok, self.engine, self.engine.request(obs, ids, b, w, chunk_index=n, rule=state.rule)

    def _batch_for(self, engine: PolicyEngine) -> InferBatch:
        if not self._batches or self._batches[-1].model is not engine.model:
            s = self.settings
            max_wait = None if s.use_sim_time else s.infer_max_wait_s
            self._batches.append(InferBatch(engine.model, s.batch_window_s, s.batch_max_rows, max_wait))
        return self._batches[-1]

    def _step_batches(self) -> None:
        """One pass of each batch that is due; reply to the decodes that ended; wake again while work remains."""
        for batch in list(self._batches):
            for key in batch.stale():
                self.count("stale_queries")
                self._fail(key, StaleError(f"waited over {batch.max_wait_s} s for a row in the batch: not decoded"))
            wait = batch.wait_s()
            if wait is None:
                if batch is not self._batches[-1]:
                    self._batches.remove(batch)  # an old engine's batch, drained
                continue
            if wait > 0:
                self.wake_in(wait)
                continue
            try:
                done = batch.step()
            except Exception as exc:  # a failed pass: every row of the batch gets an invalid chunk
                for key in batch.clear():
                    pending, _, obs, _, _ = self._inflight.pop(key)
                    pending.reply(self._decode_failed(obs, exc))
                continue
            for key, result in done:
                pending, robot, obs, tok, engine = self._inflight.pop(key)
                pending.reply(self._reply(robot, obs, tok, engine, engine.chunk(result)))
            self.count("batch_passes")
            self.count("batch_rows", batch.running + len(done))
            if len(batch):
                self.wake()

    def _fail(self, key: int, error: Exception) -> None:
        entry = self._inflight.pop(key, None)
        if entry is not None:
            entry[0].fail(error)

    def _decode_failed(self, obs: Observation, exc: Exception) -> ActionChunk:
        self.count("decode_errors")
        self.log.error("decode failed", exc_info=exc)
        return self.message(ActionChunk, episode_id=obs.episode_id, step=obs.step, valid=False,
                            reason=f"decode failed: {type(exc).__name__}: {exc}"[:512], spec_version=self.engine.spec_version)

    def _reply(self, robot: str, obs: Observation, tok: SteeringTokens | None, engine: PolicyEngine,
               inf: Inference) -> ActionChunk:
        """The chunk for a robot's observation's decode (clipped, counted, its trace kept for the next tick)."""
        r, c = inf.result, inf.chunk
        self.count("chunks_valid" if c.valid else "chunks_invalid")
        actions = self.clip(c.actions) if c.valid else None
        steered = r.window_width > 0
        self._traces.append((robot, obs, r, c, engine.spec_version))
        return self.message(
            ActionChunk, episode_id=obs.episode_id, step=obs.step, valid=c.valid, reason=c.reason,
            actions=actions, steered=steered, window_start=r.window_start,
            window_width=r.window_width, direction=tok.direction if (tok is not None and steered) else None,
            spec_version=engine.spec_version, decode_ms=r.total_ms,
        )

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """A valid chunk's actions clipped to [-action_clip, action_clip] (counted when it changes them)."""
        limit = self.settings.action_clip
        if limit is None:
            return actions
        clipped = np.clip(actions, -limit, limit)
        if not np.array_equal(clipped, actions):
            self.count("chunks_clipped")
        return clipped

    def _trace(self, obs: Observation, r, c, version: str) -> DecodeTrace:
        n = min(len(r.fast_ids), MAX_TOKENS)
        return self.message(
            DecodeTrace, episode_id=obs.episode_id, step=obs.step, ids=r.fast_ids[:n], forced=r.forced[:n],
            entropy_action=r.entropy_action[:n], entropy_full=r.entropy_full[:n],
            masked_mass=r.masked_mass[:n] if r.allowed else None, window_start=r.window_start,
            window_width=r.window_width, rule=r.rule, valid=c.valid, reason=c.reason, spec_version=version,
            prefill_ms=r.prefill_ms, per_token_ms=r.per_token_ms, total_ms=r.total_ms,
        )


def _episode(robot: str, obs: Observation) -> str:
    """An episode's id in the policy's books: episode ids are the sims' own, unique per robot only."""
    return f"{robot}/{obs.episode_id}"


def main() -> int:
    return PolicyService(PolicySettings()).run()
