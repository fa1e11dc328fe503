"""A fake policy process for the sim watchdog test: every observation gets a constant chunk.

Joint 1 moves at `TOKENSTEER_FAKE_VELOCITY` rad/s (default 0.4), gripper open, H = 10.
"""

import os
import sys

import numpy as np

from tokensteer_proto.messages import ActionChunk, Observation
from tokensteer_proto.runtime import Service
from tokensteer_proto.settings import ServiceSettings


class ConstantPolicy(Service):
    name = "policy"

    def setup(self) -> None:
        self.velocity = float(os.environ.get("TOKENSTEER_FAKE_VELOCITY", "0.4"))
        self.serve(self.keys.policy_infer, Observation, self.infer)

    def infer(self, obs: Observation) -> ActionChunk:
        actions = np.zeros((10, 8))
        actions[:, 0] = self.velocity
        return self.message(ActionChunk, episode_id=obs.episode_id, step=obs.step, valid=True, actions=actions,
                            steered=True, window_start=0, window_width=2, direction="left", spec_version="fake")


if __name__ == "__main__":
    sys.exit(ConstantPolicy(ServiceSettings()).run())
