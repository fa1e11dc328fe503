"""A test service that echoes every message type from namespace A into namespace B.

Pub/sub messages heard on their home keys in A are republished unchanged on the same keys in B
(`TOKENSTEER_ECHO_TO`); queries are answered with fixed replies, so a test process can exchange
every message type with a separate process over real Zenoh.
"""

import os
import sys

import numpy as np

from tokensteer_proto.keys import Keys
from tokensteer_proto.messages import (
    ActionChunk, DecodeTrace, DirectionIntent, EpisodeCommand, EpisodeEvent, NormStats, Observation,
    PolicySpec, RawIntentSample, RobotState, ServiceHealth, SteeringControl, SteeringTokens,
)
from tokensteer_proto.runtime import Service
from tokensteer_proto.settings import ServiceSettings


class EchoService(Service):
    name = "echo"

    def setup(self) -> None:
        out = Keys(os.environ["TOKENSTEER_ECHO_TO"])
        streams = [
            (self.keys.intent_raw("replay"), out.intent_raw("replay"), RawIntentSample),
            (self.keys.intent_direction, out.intent_direction, DirectionIntent),
            (self.keys.steering_tokens, out.steering_tokens, SteeringTokens),
            (self.keys.robot_state, out.robot_state, RobotState),
            (self.keys.policy_trace, out.policy_trace, DecodeTrace),
            (self.keys.policy_control, out.policy_control, SteeringControl),
            (self.keys.sim_events, out.sim_events, EpisodeEvent),
            (self.keys.health("probe", "p"), out.health("probe", "p"), ServiceHealth),
        ]
        for src, dst, model in streams:
            self.subscribe(src, model, lambda msg, dst=dst: self.publish(dst, msg), fifo=True)
        self.serve(self.keys.policy_infer, Observation, self.infer)
        self.serve(self.keys.sim_episode, EpisodeCommand, self.episode)
        self.serve(self.keys.policy_spec, None, self.spec)

    def infer(self, obs: Observation) -> ActionChunk:
        actions = np.full((10, 8), float(obs.step) / 100.0)
        return self.message(ActionChunk, episode_id=obs.episode_id, step=obs.step, valid=True, actions=actions, spec_version="echo")

    def episode(self, cmd: EpisodeCommand) -> EpisodeEvent:
        return self.message(EpisodeEvent, episode_id=f"{cmd.task}-{cmd.seed}", kind="started", task=cmd.task, seed=cmd.seed)

    def spec(self) -> PolicySpec:
        return self.message(PolicySpec, spec_version="echo", horizon=10, action_dim=8, normalization="quantile",
                            stats=NormStats(q01=-np.ones(8), q99=np.ones(8)), tokenizer_files={"a.json": b"{}"})


if __name__ == "__main__":
    sys.exit(EchoService(ServiceSettings()).run())
