"""Every Zenoh key expression the project uses. Nobody writes a key string anywhere else.

Keys live under `<namespace>/tokensteer/v1/`. The namespace isolates deployments (and test runs)
that share a Zenoh network; `v1` changes when a message contract breaks.

A deployment drives one robot or several. What belongs to one robot — its sim, clock, user, intent,
steering and the policy's answers to it — lives under `.../v1/robot/<robot>/`; what the deployment
shares — the policy's spec, the launcher, every service's liveliness and heartbeat — does not. One
policy service serves every robot (`every_robot`: `robot/*` key expressions, the robot read back
from each key with `robot_in`); a robot's own sim, intent and kinematics use `Keys(namespace, robot)`.
"""

from __future__ import annotations

from dataclasses import dataclass

API_VERSION = "v1"
DEFAULT_NAMESPACE = "default"
DEFAULT_ROBOT = "0"
ANY_ROBOT = "*"
_ROBOT_SEGMENT = "/robot/"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one deployment namespace."""

    namespace: str = DEFAULT_NAMESPACE
    robot: str = DEFAULT_ROBOT
    """The robot whose keys these are; `ANY_ROBOT` only through `every_robot` (subscribing, serving)."""

    def __post_init__(self) -> None:
        check_chunk("namespace", self.namespace)
        if self.robot != ANY_ROBOT:
            check_chunk("robot", self.robot)

    @property
    def prefix(self) -> str:
        return f"{self.namespace}/tokensteer/{API_VERSION}"

    @property
    def robot_prefix(self) -> str:
        return f"{self.prefix}{_ROBOT_SEGMENT}{self.robot}"

    def for_robot(self, robot: str) -> "Keys":
        """The same deployment's keys of another robot."""
        return Keys(self.namespace, robot)

    @property
    def every_robot(self) -> "Keys":
        """Key expressions matching each robot's keys (for the one service that serves them all)."""
        return Keys(self.namespace, ANY_ROBOT)

    def robot_in(self, key: str) -> str:
        """The robot a concrete robot key (of this namespace) belongs to; ValueError for another key."""
        head = f"{self.prefix}{_ROBOT_SEGMENT}"
        robot = key[len(head):].split("/", 1)[0] if key.startswith(head) else ""
        check_chunk("robot", robot)
        return robot

    # intent
    def intent_raw(self, source: str = "*") -> str:
        """RawIntentSample from plugin `source` (pub/sub)."""
        return f"{self.robot_prefix}/intent/raw/{source}"

    @property
    def intent_direction(self) -> str:
        """DirectionIntent from the intent service (pub/sub)."""
        return f"{self.robot_prefix}/intent/direction"

    # kinematics
    @property
    def steering_tokens(self) -> str:
        """SteeringTokens from the kinematics service (pub/sub)."""
        return f"{self.robot_prefix}/kinematics/steering"

    @property
    def steering_release(self) -> str:
        """SteeringRelease from the kinematics service (pub/sub)."""
        return f"{self.robot_prefix}/kinematics/release"

    # policy
    @property
    def policy_spec(self) -> str:
        """PolicySpec (queryable; also published when it changes)."""
        return f"{self.prefix}/policy/spec"

    @property
    def policy_infer(self) -> str:
        """Observation -> ActionChunk (queryable)."""
        return f"{self.robot_prefix}/policy/infer"

    @property
    def policy_trace(self) -> str:
        """DecodeTrace of every decode (pub/sub)."""
        return f"{self.robot_prefix}/policy/trace"

    @property
    def policy_control(self) -> str:
        """SteeringControl for the policy (pub/sub)."""
        return f"{self.robot_prefix}/policy/control"

    # sim
    @property
    def sim_episode(self) -> str:
        """EpisodeCommand -> EpisodeEvent (queryable)."""
        return f"{self.robot_prefix}/sim/episode"

    @property
    def sim_events(self) -> str:
        """EpisodeEvent stream (pub/sub)."""
        return f"{self.robot_prefix}/sim/events"

    @property
    def robot_state(self) -> str:
        """RobotState at control rate (pub/sub)."""
        return f"{self.robot_prefix}/sim/state"

    @property
    def sim_scene(self) -> str:
        """SceneState for viewers (pub/sub, a few Hz)."""
        return f"{self.robot_prefix}/sim/scene"

    @property
    def sim_cameras(self) -> str:
        """CameraFrames for viewers (pub/sub, a few Hz)."""
        return f"{self.robot_prefix}/sim/cameras"

    def bench(self, name: str) -> str:
        """Raw traffic of a benchmark (e.g. a Zenoh ping-pong next to the services)."""
        return f"{self.prefix}/bench/{name}"

    @property
    def user_goal(self) -> str:
        """UserGoal: where a simulated user would steer now, from the task (pub/sub)."""
        return f"{self.robot_prefix}/sim/user_goal"

    # sim clock
    @property
    def clock(self) -> str:
        """SimTime of the simulation, after every control step (pub/sub; ROS 2's `/clock`)."""
        return f"{self.robot_prefix}/clock"

    def clock_sync(self, service: str = "*") -> str:
        """SimTime -> SimTime (queryable): in lockstep the sim waits until `service` has done
        everything it does at that time."""
        return f"{self.robot_prefix}/clock/sync/{service}"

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


def check_chunk(what: str, value: str) -> None:
    """A namespace or robot id is one non-empty key chunk without Zenoh's special characters."""
    if not value or any(c in value for c in "/*$?#"):
        raise ValueError(f"{what} {value!r} must be one non-empty chunk without /*$?#")
