"""`tokensteer.client`: one typed client of a deployment, for every entry point.

    from tokensteer.client import Deployment, DeploymentSettings, PolicySetup

    with Deployment(DeploymentSettings(sim_time=True)) as dep:     # services up, ready
        spec = dep.policy_spec()
        dep.set_control(enabled=True, window_start=0, window_width=2)
        with dep.stream() as stream:
            started = dep.start_episode("block_bowl", seed=3, max_steps=300)
            episode = dep.watch(stream, started, max_steps=300)     # states, traces, end event

    with Deployment(DeploymentSettings(sim_time=True, robots=4)) as dep:   # one policy, four sims
        second = dep.robot(1)                                           # robot 1's keys, same calls

`DeploymentSettings` says what runs (typed, per service; `client.environment` is the one place it
becomes the services' environment), `settings` holds every deadline's one default. `demo`,
`steer`, the experiments and the benchmarks use it; nothing else writes a service's settings for
a deployment or queries the sim or the policy by hand.
"""

from .deployment import Deployment, DeploymentError, Robot, episode_command, fetch_spec
from .environment import service_definitions
from .settings import (COMMAND_TIMEOUT_S, END_KINDS, READY_TIMEOUT_S, SERVICES, SPEC_TIMEOUT_S, DeploymentSettings,
                       IntentSetup, PolicySetup, Sampling, SimSetup, ViewSetup, default_startup_timeout_s,
                       episode_deadline_s)
from .watch import EpisodeStream, EpisodeWatch, watch

__all__ = ["COMMAND_TIMEOUT_S", "END_KINDS", "READY_TIMEOUT_S", "SERVICES", "SPEC_TIMEOUT_S", "Deployment",
           "DeploymentError", "DeploymentSettings", "EpisodeStream", "EpisodeWatch", "IntentSetup", "PolicySetup",
           "Robot", "Sampling", "SimSetup", "ViewSetup", "default_startup_timeout_s", "episode_command", "episode_deadline_s",
           "fetch_spec", "service_definitions", "watch"]
