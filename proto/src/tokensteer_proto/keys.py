"""Every Zenoh key expression the project uses. Nobody writes a key string anywhere else.

Keys live under `<namespace>/tokensteer/v1/`. The namespace isolates deployments (and test runs)
that share a Zenoh network; `v1` changes when a message contract breaks.
"""

from __future__ import annotations

from dataclasses import dataclass

API_VERSION = "v1"
DEFAULT_NAMESPACE = "default"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one deployment namespace."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        if not self.namespace or any(c in self.namespace for c in "/*$?#"):
            raise ValueError(f"namespace {self.namespace!r} must be one non-empty chunk without /*$?#")

    @property
    def prefix(self) -> str:
        return f"{self.namespace}/tokensteer/{API_VERSION}"

    # intent
    def intent_raw(self, source: str = "*") -> str:
        """RawIntentSample from plugin `source` (pub/sub)."""
        return f"{self.prefix}/intent/raw/{source}"

    @property
    def intent_direction(self) -> str:
        """DirectionIntent from the intent service (pub/sub)."""
        return f"{self.prefix}/intent/direction"

    # kinematics
    @property
    def steering_tokens(self) -> str:
        """SteeringTokens from the kinematics service (pub/sub)."""
        return f"{self.prefix}/kinematics/steering"

    @property
    def steering_release(self) -> str:
        """SteeringRelease from the kinematics service (pub/sub)."""
        return f"{self.prefix}/kinematics/release"

    # policy
    @property
    def policy_spec(self) -> str:
        """PolicySpec (queryable; also published when it changes)."""
        return f"{self.prefix}/policy/spec"

    @property
    def policy_infer(self) -> str:
        """Observation -> ActionChunk (queryable)."""
        return f"{self.prefix}/policy/infer"

    @property
    def policy_trace(self) -> str:
        """DecodeTrace of every decode (pub/sub)."""
        return f"{self.prefix}/policy/trace"

    @property
    def policy_control(self) -> str:
        """SteeringControl for the policy (pub/sub)."""
        return f"{self.prefix}/policy/control"

    # sim
    @property
    def sim_episode(self) -> str:
        """EpisodeCommand -> EpisodeEvent (queryable)."""
        return f"{self.prefix}/sim/episode"

    @property
    def sim_events(self) -> str:
        """EpisodeEvent stream (pub/sub)."""
        return f"{self.prefix}/sim/events"

    @property
    def robot_state(self) -> str:
        """RobotState at control rate (pub/sub)."""
        return f"{self.prefix}/sim/state"

    @property
    def sim_scene(self) -> str:
        """SceneState for viewers (pub/sub, a few Hz)."""
        return f"{self.prefix}/sim/scene"

    @property
    def sim_cameras(self) -> str:
        """CameraFrames for viewers (pub/sub, a few Hz)."""
        return f"{self.prefix}/sim/cameras"

    def bench(self, name: str) -> str:
        """Raw traffic of a benchmark (e.g. a Zenoh ping-pong next to the services)."""
        return f"{self.prefix}/bench/{name}"

    @property
    def user_goal(self) -> str:
        """UserGoal: where a simulated user would steer now, from the task (pub/sub)."""
        return f"{self.prefix}/sim/user_goal"

    # sim clock
    @property
    def clock(self) -> str:
        """SimTime of the simulation, after every control step (pub/sub; ROS 2's `/clock`)."""
        return f"{self.prefix}/clock"

    def clock_sync(self, service: str = "*") -> str:
        """SimTime -> SimTime (queryable): in lockstep the sim waits until `service` has done
        everything it does at that time."""
        return f"{self.prefix}/clock/sync/{service}"

    # the local launcher (`tokensteer up`)
    @property
    def launcher(self) -> str:
        """LauncherCommand -> LauncherEvent (queryable)."""
        return f"{self.prefix}/launcher/command"

    # every service
    def alive(self, service: str = "*", instance: str = "*") -> str:
        """Liveliness token of a running service."""
        return f"{self.prefix}/alive/{service}/{instance}"

    def health(self, service: str = "*", instance: str = "*") -> str:
        """ServiceHealth heartbeat (pub/sub)."""
        return f"{self.prefix}/health/{service}/{instance}"
