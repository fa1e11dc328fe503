"""The policy service: spec queries, inference queries with Token Steering, run-time control, traces.

- `keys.policy_spec` (queryable, bodiless): the PolicySpec; also published at start and whenever
  the engine changes (`swap_engine`).
- `keys.policy_infer` (queryable): Observation -> ActionChunk. Queries of different episodes are
  decoded together (`batching.py`, `batch_window_s`; 0: one at a time). The newest SteeringTokens (a newer
  message supersedes older ones) are injected only if unexpired
  (now <= expires, on the service's clock: sim time with `use_sim_time`), built for the
  current spec_version, for this episode (or for no particular episode), of the spec's shape and
  with ids in the FAST range, and not withdrawn by a later SteeringRelease (`keys.steering_release`);
  otherwise the decode is unsteered. Tokens stamped in the future (beyond `clock_skew_s`) or valid
  for longer than `steering_max_ttl_s` are refused on arrival.
- `keys.policy_control` (sub): SteeringControl toggles steering and sets b, w and the steering rule.
- `keys.policy_trace` (pub): a DecodeTrace of every decode, published on the next tick (<= 0.1 s)
  so that computing its statistics never delays the chunk.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from tokensteer_proto.clock import SimClock
from tokensteer_proto.messages import (MAX_TOKENS, ActionChunk, DecodeTrace, Observation, PolicySpec, SimTime,
                                      SteeringControl, SteeringRelease, SteeringTokens)
from tokensteer_proto.errors import StaleError
from tokensteer_proto.runtime import Pending, Service

from .batching import InferBatch
from .engine import PROMPT_FORMAT, Inference, PolicyEngine
from .settings import PolicySettings


class PolicyService(Service):
    name = "policy"
    clock_upstream = ("kinematics",)
    tick_hz = 10.0
    settings: PolicySettings

    def __init__(self, settings: PolicySettings, engine: PolicyEngine | None = None) -> None:
        super().__init__(settings)
        self.engine = engine if engine is not None else PolicyEngine.from_settings(settings)
        self.enabled = settings.steering_enabled
        self.b = settings.window_start
        self.w = settings.window_width
        self.rule = settings.steering_rule
        self._steering: SteeringTokens | None = None
        self._released_at = 0.0
        self._traces: list[tuple[Observation, object, object, str]] = []
        self._next_engine: PolicyEngine | None = None
        self._episode_chunks: OrderedDict[str, int] = OrderedDict()
        """Chunks decoded so far for each recent episode: the engine samples only an episode's first chunks."""
        self._batches: list[InferBatch] = []
        """The batch decoding now (last) and those of engines swapped out, finishing their rows."""
        self._inflight: dict[int, tuple[Pending, Observation, SteeringTokens | None, PolicyEngine]] = {}
        self._next_key = 0
        self._control_in = self._steering_in = self._release_in = None  # inboxes, declared in setup()
        self._spec = self._make_spec()

    # ------------------------------------------------------------------ setup
    def setup(self) -> None:
        self.serve(self.keys.policy_spec, None, self.on_spec)
        # a query that waited behind a slow decode is not decoded: the sim has given up on it by then.
        # On sim time nobody gives up (a lockstep sim waits for its answer), so none is stale.
        max_wait = None if self.settings.use_sim_time else self.settings.infer_max_wait_s
        if self.settings.batch_window_s > 0:
            self.serve(self.keys.policy_infer, Observation, self.on_infer_batched, max_wait_s=max_wait, deferred=True)
        else:
            self.serve(self.keys.policy_infer, Observation, self.on_infer, max_wait_s=max_wait)
        # polled (no handler) so that an inference always sees what arrived before it
        self._control_in = self.subscribe(self.keys.policy_control, SteeringControl, fifo=True)
        self._steering_in = self.subscribe(self.keys.steering_tokens, SteeringTokens, fifo=True)
        self._release_in = self.subscribe(self.keys.steering_release, SteeringRelease, fifo=True)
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
        for obs, r, c, version in traces:
            self.publish(self.keys.policy_trace, self._trace(obs, r, c, version))

    def _pump(self) -> None:
        if self._control_in is None or self._steering_in is None or self._release_in is None:
            return
        self._apply_engine()
        for msg in self._control_in.drain():
            self.on_control(msg)
        # tokens and releases in the order they were made, so a release drops only older tokens
        for msg in sorted([*self._steering_in.drain(), *self._release_in.drain()], key=lambda m: m.stamp):
            (self.on_release if isinstance(msg, SteeringRelease) else self.on_steering)(msg)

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
        self._steering = None
        self._spec = self._make_spec()
        self.publish(self.keys.policy_spec, self._spec)
        self.log.info("spec changed", extra={"spec_version": engine.spec_version})

    @property
    def steering(self) -> SteeringTokens | None:
        """The steering tokens a decode may use now (the newest accepted), None when none stand."""
        return self._steering

    def pending_traces(self) -> list[DecodeTrace]:
        """The traces of decodes not published yet (they go out on the next tick), oldest first."""
        return [self._trace(*entry) for entry in self._traces]

    # --------------------------------------------------------------- handlers
    def on_spec(self) -> PolicySpec:
        return self._spec

    def on_control(self, msg: SteeringControl) -> None:
        self.enabled, self.b, self.w, self.rule = msg.enabled, msg.window_start, msg.window_width, msg.rule
        self.log.info("steering control", extra={"enabled": self.enabled, "b": self.b, "w": self.w,
                                                 "rule": self.rule.text()})

    def on_steering(self, msg: SteeringTokens) -> None:
        """Keep the newest tokens; refuse (and count) any from the future or with an overlong life."""
        if msg.stamp <= self._released_at:
            self.count("steering_before_release")  # made before a release that already arrived
            return
        if msg.stamp > self.clock.now() + self.settings.clock_skew_s:  # the stamps are on the service clock
            self.count("steering_refused_future")
        elif msg.expires - msg.stamp > self.settings.steering_max_ttl_s:
            self.count("steering_refused_ttl")
        elif self._steering is None or msg.stamp >= self._steering.stamp:
            self._steering = msg

    def on_release(self, msg: SteeringRelease) -> None:
        """The intent ended: drop the tokens made before the release."""
        self._released_at = max(self._released_at, msg.stamp)
        if self._steering is not None and self._steering.stamp <= msg.stamp:
            self._steering = None
            self.count("steering_released")

    def usable_steering(self, obs: Observation, now: float | None = None) -> tuple[SteeringTokens | None, str]:
        """The steering tokens to inject for `obs`, or None and why not."""
        tok = self._steering
        if not self.enabled:
            return None, "disabled"
        if tok is None:
            return None, "none"
        now = self.clock.now() if now is None else now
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

    def on_infer(self, obs: Observation) -> ActionChunk:
        """Decode one observation alone, now (`batch_window_s` = 0, and the tests)."""
        try:
            tok, engine, request = self._request(obs)
            inference = engine.run(request)
        except Exception as exc:  # a decode failure is an invalid chunk, never a crash
            return self._decode_failed(obs, exc)
        return self._reply(obs, tok, engine, inference)

    def on_infer_batched(self, obs: Observation, pending: Pending) -> None:
        """Queue the observation's decode in the running batch; `poll` replies when it ends."""
        key, self._next_key = self._next_key, self._next_key + 1
        try:
            tok, engine, request = self._request(obs)
            batch = self._batch_for(engine)
            old = batch.add(key, request, obs.episode_id, arrived=pending.arrived)
        except Exception as exc:  # a request the decoder refuses: an invalid chunk for this episode only
            pending.reply(self._decode_failed(obs, exc))
            return
        self._inflight[key] = (pending, obs, tok, engine)
        if old is not None:
            self.count("superseded_queries")
            self._fail(old, StaleError("a newer observation of the episode came before this one was decoded"))
        self.wake()

    def _request(self, obs: Observation):
        """(steering used, engine, DecodeRequest) for an observation, with the steering and control
        that arrived before it."""
        if isinstance(self.clock, SimClock):  # lockstep: the steering made for this instant is in first
            self.sync_upstream(self.message(SimTime, time=obs.stamp, step=obs.step, episode_id=obs.episode_id))
        self._pump()
        tok, why = self.usable_steering(obs)
        self.count(f"steering_{why}")
        ids = tok.ids.tolist() if tok is not None else []
        b, w = (self.b, self.w) if tok is not None else (0, 0)
        n = self._episode_chunks.pop(obs.episode_id, 0)
        self._episode_chunks[obs.episode_id] = n + 1
        while len(self._episode_chunks) > 1024:
            self._episode_chunks.popitem(last=False)
        return tok, self.engine, self.engine.request(obs, ids, b, w, chunk_index=n, rule=self.rule)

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
                    pending, obs, _, _ = self._inflight.pop(key)
                    pending.reply(self._decode_failed(obs, exc))
                continue
            for key, result in done:
                pending, obs, tok, engine = self._inflight.pop(key)
                pending.reply(self._reply(obs, tok, engine, engine.chunk(result)))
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

    def _reply(self, obs: Observation, tok: SteeringTokens | None, engine: PolicyEngine, inf: Inference) -> ActionChunk:
        """The chunk for an observation's decode (clipped, counted, its trace kept for the next tick)."""
        r, c = inf.result, inf.chunk
        self.count("chunks_valid" if c.valid else "chunks_invalid")
        actions = self.clip(c.actions) if c.valid else None
        steered = r.window_width > 0
        self._traces.append((obs, r, c, engine.spec_version))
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


def main() -> int:
    return PolicyService(PolicySettings()).run()
