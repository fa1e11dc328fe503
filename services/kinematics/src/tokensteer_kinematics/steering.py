"""Direction -> joint velocity -> action chunk -> steering tokens (the paper's TS input, Sec. 3).

q̇ = J⁺(q)·m·u with a damped least-squares pseudo-inverse (damping grows as the smallest singular
value of J falls below a threshold), then every limit is met by scaling the *whole* vector (so
the tool keeps its direction): joint-velocity limits, joint-position limits over the horizon
(a joint that would cross its limit is first taken out of the solve, if the other joints can
still move the tool the same way faster), and the policy's action range. The chunk repeats q̇
for H steps, with the gripper column holding the current gripper command; it is normalised
as the policy normalises and FAST-encoded with the policy's tokenizer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tokensteer_proto import fast, messages, robot
from tokensteer_proto.errors import IntentError, SpecMismatchError, TokenizationError
from tokensteer_proto.messages import PolicySpec, SteeringTokens
from tokensteer_proto.normalize import Normalizer

from .model import PandaModel, default_model

N_JOINTS = 7


@dataclass(frozen=True)
class Limits:
    """How hard the solver is allowed to push the arm."""

    damping_threshold: float = 0.05
    """Smallest singular value of J (m/rad) below which damping starts."""
    damping_max: float = 0.05
    """Damping λ reached at a singularity (σ_min = 0)."""
    velocity_fraction: float = 1.0
    """Fraction of the Panda's datasheet joint-velocity limits that may be used."""
    position_margin: float = 0.02
    """No joint may come closer than this (rad) to its position limit within the horizon."""
    min_cosine: float = 0.99
    """A solve that drops a joint at its limit is used only if the tool still moves this straight."""


@dataclass(frozen=True)
class SteeringSpec:
    """What the steering needs from a policy spec: shapes, rate, normaliser and tokenizer."""

    version: str
    horizon: int
    action_dim: int
    control_hz: float
    normalizer: Normalizer
    tokenizer: fast.FastTokenizer

    @classmethod
    def from_policy_spec(cls, spec: PolicySpec) -> SteeringSpec:
        """Check and compile a PolicySpec. Raises SpecMismatchError or TokenizationError."""
        robot.check_policy_spec(spec)
        # the shape fills a public (byte-level) FAST config's null time_horizon / action_dim
        tok = fast.load_blob(dict(spec.tokenizer_files), time_horizon=spec.horizon, action_dim=spec.action_dim)
        if (tok.time_horizon, tok.action_dim) != (spec.horizon, spec.action_dim):
            raise SpecMismatchError(f"tokenizer is for ({tok.time_horizon}, {tok.action_dim}) chunks, "
                                    f"spec says ({spec.horizon}, {spec.action_dim})")
        return cls(spec.spec_version, spec.horizon, spec.action_dim, spec.control_hz, Normalizer.from_spec(spec), tok)

    @property
    def horizon_s(self) -> float:
        return self.horizon / self.control_hz

    def encodable_range(self) -> tuple[float, float]:
        """Normalised values a constant column may take and still encode (quantile: within [-1, 1])."""
        dc = np.sqrt(self.horizon) * self.tokenizer.scale
        lo, hi = (self.tokenizer.min_token - 0.49) / dc, (self.tokenizer.max_token + 0.49) / dc  # rint stays inside
        if self.normalizer.mode == "quantile":
            lo, hi = max(lo, -1.0), min(hi, 1.0)
        return lo, hi


def resolve_direction(direction: str | None = None, vector: np.ndarray | None = None) -> tuple[np.ndarray, str | None]:
    """A named direction or a 3-vector -> (unit vector in the base frame, name or None).

    Raises IntentError for an unknown name, a non-finite, wrong-sized or zero vector, or a name
    that contradicts the vector.
    """
    named = None
    if direction is not None:
        if direction not in messages.DIRECTION_VECTORS:
            raise IntentError(f"unknown direction {direction!r}; known: {sorted(messages.DIRECTION_VECTORS)}")
        named = np.array(messages.DIRECTION_VECTORS[direction], dtype=float)
    if vector is None:
        if named is None:
            raise IntentError("an intent needs a direction or a vector")
        return named, direction
    v = np.asarray(vector, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise IntentError(f"direction vector must be 3 finite numbers, got {v!r}")
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise IntentError("direction vector has zero norm")
    u = v / norm
    if named is not None and float(u @ named) < 1.0 - 1e-6:
        raise IntentError(f"vector {u.round(3).tolist()} is not the direction {direction!r}")
    return u, direction


def damped_pinv(jac: np.ndarray, threshold: float, max_damping: float) -> np.ndarray:
    """Damped least-squares pseudo-inverse: λ² = (1 − (σ_min/ε)²)·λ_max² when σ_min < ε, else 0."""
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    sigma_min = s[-1] if s.size else 0.0
    lam2 = 0.0 if sigma_min >= threshold else (1.0 - (sigma_min / threshold) ** 2) * max_damping**2
    inv = np.divide(s, s * s + lam2, out=np.zeros_like(s), where=(s * s + lam2) > 0)
    return (vt.T * inv) @ u.T


def _position_scale(q: np.ndarray, qd: np.ndarray, model: PandaModel, horizon_s: float, margin: float) -> np.ndarray:
    """Per joint, the largest scale of qd that keeps it `margin` inside its limits over the horizon."""
    room = np.where(qd > 0, model.upper - margin - q, q - (model.lower + margin))
    room = np.maximum(room, 0.0)
    travel = np.abs(qd) * horizon_s
    return np.divide(room, travel, out=np.full_like(qd, np.inf), where=travel > 1e-12)


def joint_velocity(model: PandaModel, q: np.ndarray, velocity: np.ndarray, horizon_s: float,
                   limits: Limits = Limits()) -> np.ndarray:
    """Joint velocity (rad/s) moving the tool point at `velocity` (m/s, base frame), within limits."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(velocity, dtype=float)
    speed = float(np.linalg.norm(v))
    if speed == 0.0:
        return np.zeros(N_JOINTS)
    u = v / speed
    jac = model.jacobian(q)
    vmax = model.velocity_limit * limits.velocity_fraction
    active = np.ones(N_JOINTS, dtype=bool)
    best, best_gain = np.zeros(N_JOINTS), -np.inf
    for _ in range(N_JOINTS - 2):
        qd = np.zeros(N_JOINTS)
        qd[active] = damped_pinv(jac[:, active], limits.damping_threshold, limits.damping_max) @ v
        per_joint = _position_scale(q, qd, model, horizon_s, limits.position_margin)
        scale = min(1.0, float(per_joint.min()), float(np.min(vmax / np.maximum(np.abs(qd), 1e-12))))
        moved = jac @ (qd * scale)
        gain = float(moved @ u)
        straight = gain / max(float(np.linalg.norm(moved)), 1e-12)
        if gain > best_gain and (straight >= limits.min_cosine or not best_gain > -np.inf):
            best, best_gain = qd * scale, gain
        blocked = active & (per_joint < 1.0)
        if not blocked.any() or active.sum() - blocked.sum() < 3:
            break
        active &= ~blocked
    return best


def steering_chunk(direction: str | None, vector: np.ndarray | None, magnitude: float, q: np.ndarray,
                   gripper: float, spec: SteeringSpec | PolicySpec, *, model: PandaModel | None = None,
                   limits: Limits = Limits(), fit_range: bool = True) -> tuple[np.ndarray, float]:
    """The H x D steering chunk (raw action units) and its speed scale.

    speed_scale = (tool speed along u that the chunk produces) / magnitude, in [0, 1]: below 1 when
    joint limits, damping or the policy's action range slowed it down. With `fit_range`, the whole
    velocity is scaled so that its normalised values stay encodable (inside [-1, 1] for quantile
    normalisation) instead of clipping one joint and bending the direction.
    Raises IntentError (bad direction, magnitude, q, gripper) or SpecMismatchError.
    """
    spec = spec if isinstance(spec, SteeringSpec) else SteeringSpec.from_policy_spec(spec)
    model = model or default_model()
    u, _ = resolve_direction(direction, vector)
    if not (np.isfinite(magnitude) and 0.0 < magnitude <= 2.0):
        raise IntentError(f"magnitude {magnitude} m/s must be in (0, 2]")
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
        raise IntentError(f"joint positions must be 7 finite numbers, got shape {q.shape}")
    if not (np.isfinite(gripper) and 0.0 <= gripper <= 1.0):
        raise IntentError(f"gripper command {gripper} must be in [0, 1]")
    qd = joint_velocity(model, q, magnitude * u, spec.horizon_s, limits)
    action = np.append(qd, gripper)
    if fit_range:
        action[:N_JOINTS] *= _range_scale(spec, action)
    chunk = np.tile(action, (spec.horizon, 1))
    speed_scale = float(np.clip((model.jacobian(q) @ action[:N_JOINTS]) @ u / magnitude, 0.0, 1.0))
    return chunk, speed_scale


def _range_scale(spec: SteeringSpec, action: np.ndarray) -> float:
    """Largest s in [0, 1] keeping every normalised joint velocity s·q̇_i encodable.

    Normalisation is affine per dimension, y_i(s) = a_i + b_i·s, so each joint bounds s linearly."""
    lo, hi = spec.encodable_range()
    rest = action.copy()
    rest[:N_JOINTS] = 0.0
    a = spec.normalizer.normalize(rest, clip=False)[:N_JOINTS]
    b = spec.normalizer.normalize(action, clip=False)[:N_JOINTS] - a
    s = 1.0
    for ai, bi in zip(a, b):
        if not lo <= ai <= hi:
            continue  # zero velocity itself is out of range: scaling cannot help this joint
        if bi > 1e-12:
            s = min(s, (hi - ai) / bi)
        elif bi < -1e-12:
            s = min(s, (lo - ai) / bi)
    return max(0.0, s)


def encode_chunk(chunk: np.ndarray, spec: SteeringSpec) -> np.ndarray:
    """Normalise a raw chunk as the policy does and FAST-encode it (ids in the tokenizer's space)."""
    lo, hi = spec.encodable_range()
    normalised = np.clip(spec.normalizer.normalize(chunk), lo, hi)
    ids = spec.tokenizer.encode(normalised)
    if ids.shape[0] > messages.MAX_TOKENS:
        raise TokenizationError(f"chunk needs {ids.shape[0]} tokens, over {messages.MAX_TOKENS}")
    return ids


def steering_tokens(direction: str | None, vector: np.ndarray | None, magnitude: float, q: np.ndarray,
                    gripper: float, spec: SteeringSpec | PolicySpec, *, sender: str = "kinematics", seq: int = 0,
                    ttl_s: float = 0.5, episode_id: str | None = None, now: float | None = None,
                    model: PandaModel | None = None, limits: Limits = Limits(), fit_range: bool = True) -> SteeringTokens:
    """Build the SteeringTokens message for one intent at joint state `q` (library entry point)."""
    spec = spec if isinstance(spec, SteeringSpec) else SteeringSpec.from_policy_spec(spec)
    u, name = resolve_direction(direction, vector)
    chunk, speed_scale = steering_chunk(name, u, magnitude, q, gripper, spec, model=model, limits=limits,
                                        fit_range=fit_range)
    ids = encode_chunk(chunk, spec)
    stamp = time.time() if now is None else now
    return SteeringTokens(
        stamp=stamp, seq=seq, sender=sender, ids=ids, chunk=chunk, direction=name, vector=u,
        magnitude=magnitude, speed_scale=speed_scale, q=np.asarray(q, dtype=float), horizon=spec.horizon,
        spec_version=spec.version, episode_id=episode_id, expires=stamp + ttl_s,
    )
