"""A scripted fake policy service for the sim's tests (serves policy/infer over real Zenoh)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tokensteer_proto.messages import ActionChunk, NormStats, Observation, PolicySpec
from tokensteer_proto.runtime import Service
from tokensteer_proto.settings import ServiceSettings


def constant_chunk(velocity: float = 0.3, joint: int = 0, horizon: int = 10) -> Callable[[Observation], np.ndarray]:
    def make(obs: Observation) -> np.ndarray:
        a = np.zeros((horizon, 8))
        a[:, joint] = velocity
        return a

    return make


class FakePolicy(Service):
    """Answers every observation with `make(obs)` (an H x 8 array), or an invalid chunk when it returns None."""

    name = "policy"

    def __init__(self, settings: ServiceSettings, make: Callable[[Observation], np.ndarray | None], steered: bool = False,
                 spec: dict | None = None) -> None:
        super().__init__(settings)
        self.make = make
        self.steered = steered
        self.spec = spec
        """PolicySpec fields that differ from a plain 8-D joint-velocity spec; None: serve no spec."""
        self.observations: list[Observation] = []

    def setup(self) -> None:
        self.serve(self.keys.policy_infer, Observation, self.on_observation)
        if self.spec is not None:
            self.serve(self.keys.policy_spec, None, self.on_spec)

    def on_spec(self) -> PolicySpec:
        fields = {"spec_version": "fake", "horizon": 10, "action_dim": 8, "normalization": "identity",
                  "stats": NormStats(), "tokenizer_files": {}, **self.spec}
        return self.message(PolicySpec, **fields)

    def on_observation(self, obs: Observation) -> ActionChunk:
        self.observations.append(obs)
        actions = self.make(obs)
        if actions is None:
            return self.message(ActionChunk, episode_id=obs.episode_id, step=obs.step, valid=False,
                                reason="malformed decode", spec_version="fake")
        return self.message(ActionChunk, episode_id=obs.episode_id, step=obs.step, valid=True, actions=actions,
                            steered=self.steered, window_start=0, window_width=2 if self.steered else 0,
                            direction="left" if self.steered else None, spec_version="fake")
