"""Typed deployment settings -> the services' definitions (compose.yaml's, with environment on top).

The one module that writes a service's `TOKENSTEER_*` variables for a deployment; everything else
says what it wants with `DeploymentSettings`.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from tokensteer_policy.policy_dir import PolicyDir

from ..definitions import ServiceDefinition, load_definitions
from .settings import MANY_ROBOTS_BATCH_WINDOW_S, ROBOT_SERVICES, DeploymentSettings, IntentSetup, PolicySetup, SimSetup, ViewSetup, robot_instance


def _env(values: dict[str, Any]) -> dict[str, str]:
    """`TOKENSTEER_<NAME>` for every value that is not None (booleans as true/false, dicts as JSON)."""
    out = {}
    for name, value in values.items():
        if value is None:
            continue
        if isinstance(value, bool):
            text = str(value).lower()
        elif isinstance(value, (dict, list, tuple)) and not isinstance(value, str):
            text = json.dumps(value) if isinstance(value, dict) else ",".join(map(str, value))
        else:
            text = str(value)
        out[f"TOKENSTEER_{name.upper()}"] = text
    return out


def policy_model(setup: PolicySetup) -> tuple[dict[str, str], str]:
    """The policy service's model settings and a line saying which model it is."""
    if setup.tiny:
        return _env({"backend": "tiny"}), "the tiny random pi0-FAST (tests; its motion is meaningless)"
    if setup.policy is not None:
        root = setup.policy.root.resolve()
        return _env({"backend": "checkpoint", "policy_dir": root}), f"policy directory {root}"
    embedded = PolicyDir.embedded()
    if embedded.config.is_file():
        return (_env({"backend": "embedded"}),
                f"embedded policy {embedded.root} (trained in this sim; see docs/embedded-policy.md)")
    return (_env({"backend": "tiny"}),
            "NOT BUILT YET: no trained embedded policy is shipped; the policy service runs a RANDOMLY "
            "initialised tiny pi0-FAST, so apart from the steered tokens its motion is meaningless")


def policy_environment(setup: PolicySetup) -> dict[str, str]:
    """Everything the policy service is told."""
    from tokensteer_policy.settings import EMBEDDED_EXECUTE_STEPS

    env, _ = policy_model(setup)
    execute = setup.execute_steps
    if execute is None and setup.policy is not None and setup.policy.built_here:
        execute = EMBEDDED_EXECUTE_STEPS  # built by this project like the embedded one: run it as that is run
    s = setup.sampling
    env.update(_env({"window_start": setup.window_start, "window_width": setup.window_width, "execute_steps": execute,
                     "infer_max_wait_s": setup.infer_max_wait_s, "batch_window_s": setup.batch_window_s}))
    if s is not None:
        env.update(_env({"sampling": s.mode, "sample_first": s.first, "sample_chunks": s.chunks, "seed": s.seed}))
    return env


def intent_environment(setup: IntentSetup) -> dict[str, str]:
    env = _env({"intent_plugins": setup.plugins, "plugin_options": setup.plugin_options})
    if setup.magnitude is not None:
        env["TOKENSTEER_FILTER__MAGNITUDE"] = str(setup.magnitude)
    return env


def sim_environment(setup: SimSetup) -> dict[str, str]:
    record = setup.record if setup.record is not None else (True if setup.record_root is not None else None)
    return _env({"record": record, "record_root": None if setup.record_root is None else Path(setup.record_root).resolve(),
                 "real_time": setup.real_time, "execute_steps": setup.execute_steps,
                 "interrupt_on_steering": setup.interrupt_on_steering, "max_steps": setup.max_steps,
                 "chunk_timeout_s": setup.chunk_timeout_s, "policy_spec_timeout_s": setup.policy_spec_timeout_s,
                 "width": setup.camera_size, "height": setup.camera_size, "view_hz": setup.view_hz,
                 "view_size": setup.view_size})


def view_definition(setup: ViewSetup) -> ServiceDefinition:
    """`tokensteer view` as a service of the deployment."""
    return ServiceDefinition("view", ["python", "-m", "tokensteer_view"], _env({
        "viewer": setup.viewer, "grpc_port": setup.grpc_port, "web_port": setup.web_port,
        "save_dir": None if setup.save_dir is None else Path(setup.save_dir).resolve()}))


def robot_definition(definition: ServiceDefinition, robot: int) -> ServiceDefinition:
    """Robot `robot`'s own copy of a robot service: its own name, `TOKENSTEER_ROBOT`, and (the sim)
    its own recording directory."""
    env = {**definition.environment, "TOKENSTEER_ROBOT": str(robot)}
    if env.get("TOKENSTEER_RECORD_ROOT"):
        env["TOKENSTEER_RECORD_ROOT"] = str(Path(env["TOKENSTEER_RECORD_ROOT"]) / f"robot-{robot}")
    return replace(definition, name=robot_instance(definition.name, robot), environment=env)


def service_definitions(settings: DeploymentSettings, compose: Path | None = None) -> list[ServiceDefinition]:
    """compose.yaml's services (those of `settings.only`), set as `settings` says, each robot
    service once per robot (`settings.robots`), plus the view."""
    policy = settings.policy
    if settings.robots > 1 and policy.batch_window_s is None:
        policy = replace(policy, batch_window_s=MANY_ROBOTS_BATCH_WINDOW_S)
    overrides = {"intent": intent_environment(settings.intent), "policy": policy_environment(policy),
                 "sim": sim_environment(settings.sim), "kinematics": {}}
    known = load_definitions(compose)
    unknown = sorted(set(settings.only or ()) - {d.name for d in known})
    if unknown:
        raise ValueError(f"unknown services {unknown}; known: {[d.name for d in known]}")
    defs = []
    for d in known:
        if settings.only is not None and d.name not in settings.only:
            continue
        d = replace(d, environment={**d.environment, **overrides.get(d.name, {})})
        defs.append(d)
        if d.name in ROBOT_SERVICES:
            defs += [robot_definition(d, robot) for robot in range(1, settings.robots)]
    if settings.view is not None:
        defs.append(view_definition(settings.view))
    return defs
