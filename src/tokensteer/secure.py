"""The secured deployment profile: who may do what on Zenoh, and the files that enforce it.

- **Authentication**: every service, and the operator (launcher, `tokensteer status/restart/down`,
  the demo), has its own user name and a random password (Zenoh `usrpwd`); the router holds the
  dictionary and refuses any session that does not log in.
- **Access control**: the router's ACL denies everything by default; each user is allowed exactly
  its own part of the key space (`grants()`): what it publishes, subscribes to, serves and asks,
  its own liveliness token and heartbeat. A service cannot publish on another service's keys.
- **Encryption**: TLS on every link (a private CA made here with `openssl`; the router's
  certificate names `localhost`, `127.0.0.1`, `router` and any extra hosts). usrpwd alone
  authenticates but does not encrypt.

`write_profile(directory, keys)` writes `acl.json5`, `users.txt` (router side), `<user>.env`
(client side: the TOKENSTEER_ZENOH__* settings of that user), `ca.pem`, `router.pem`,
`router-key.pem` and `router.json5` (the same, as an `eclipse/zenoh` router config). `tokensteer up --secure` makes a fresh profile per deployment;
`tokensteer secure-init` makes one for compose (see docs/security.md).
"""

from __future__ import annotations

import json
import os
import secrets
import subprocess
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from tokensteer_proto.keys import Keys

OPERATOR = "operator"
"""The person's tools: the launcher, status, restart, down, the demo."""


@dataclass(frozen=True)
class Grants:
    """One user's part of the key space."""

    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    serve: tuple[str, ...] = ()
    ask: tuple[str, ...] = ()
    watch_alive: bool = False
    """May see every liveliness token (who is up)."""


def grants(keys: Keys) -> dict[str, Grants]:
    """Every user of a deployment and what it may do. Services get exactly the keys they use
    (on sim time, `use_sim_time`: each follower reads `keys.clock` and serves its own
    `keys.clock_sync`, which the sim asks in lockstep). The sim, intent and kinematics users are
    robot `keys.robot`'s: a secured deployment drives one robot."""
    every = keys.every_robot

    def follower(name: str, g: Grants) -> Grants:
        return Grants(g.publish, (*g.subscribe, keys.clock), (*g.serve, keys.clock_sync(name)), g.ask, g.watch_alive)

    return {
        "kinematics": follower("kinematics", Grants(publish=(keys.steering_tokens, keys.steering_release), ask=(keys.policy_spec,),
                                                    subscribe=(keys.intent_direction, keys.policy_spec, keys.robot_state))),
        # the scripted plugins read the robot's state, the episode events and the simulated user's goal
        "intent": follower("intent", Grants(publish=(keys.intent_direction, keys.intent_raw()),
                                            subscribe=(keys.robot_state, keys.sim_events, keys.user_goal))),
        # one policy serves every robot: its robot keys are every robot's (`robot/*`)
        "policy": follower("policy", Grants(publish=(keys.policy_spec, every.policy_trace), serve=(keys.policy_spec, every.policy_infer),
                                            subscribe=(every.policy_control, every.steering_tokens, every.steering_release, every.clock),
                                            ask=(every.clock_sync("kinematics"),))),
        # the sim watches the steering (its interrupt), publishes the scene and cameras for viewers,
        # its clock and the simulated user's goal, and asks the followers to catch up in lockstep
        "sim": Grants(publish=(keys.sim_events, keys.robot_state, keys.sim_scene, keys.sim_cameras, keys.clock, keys.user_goal),
                      serve=(keys.sim_episode,), subscribe=(keys.steering_tokens, keys.steering_release),
                      ask=(keys.policy_spec, keys.policy_infer, keys.clock_sync())),
        OPERATOR: Grants(publish=(keys.policy_control,), subscribe=(f"{keys.prefix}/**",), serve=(keys.launcher,),
                         ask=(keys.sim_episode, keys.policy_spec, keys.launcher), watch_alive=True),
    }


def acl(keys: Keys, users: dict[str, Grants] | None = None) -> dict:
    """The router's `access_control` section: deny by default, each user allowed its grants.

    Zenoh checks a message where it enters the router (ingress, from its sender) and where it
    leaves (egress, to each receiver), so every grant is a pair: a publisher may put (ingress)
    and learn who subscribes (egress declarations); a subscriber may declare (ingress) and
    receive (egress); a queryable may declare and reply (ingress) and receive queries (egress);
    a caller may query (ingress) and receive replies (egress).
    """
    rules: list[dict] = []
    policies: list[dict] = []
    for user, g in (users or grants(keys)).items():
        ids: list[str] = []

        def allow(kind: str, messages: list[str], flow: str, key_exprs: Iterable[str]) -> None:
            key_exprs = list(key_exprs)
            if key_exprs:
                rules.append({"id": f"{user}-{kind}", "permission": "allow", "messages": messages, "flows": [flow],
                              "key_exprs": key_exprs})
                ids.append(f"{user}-{kind}")

        own = [keys.health(user, "*")] if user != OPERATOR else []
        allow("publish", ["put", "delete"], "ingress", [*g.publish, *own])
        allow("publish-interest", ["declare_subscriber"], "egress", [*g.publish, *own])
        allow("subscribe", ["declare_subscriber"], "ingress", g.subscribe)
        allow("subscribe-data", ["put", "delete"], "egress", g.subscribe)
        allow("serve", ["declare_queryable", "reply"], "ingress", g.serve)
        allow("serve-queries", ["query"], "egress", g.serve)
        allow("ask", ["query"], "ingress", g.ask)
        allow("ask-replies", ["reply"], "egress", g.ask)
        allow("ask-interest", ["declare_queryable"], "egress", g.ask)
        allow("token", ["liveliness_token"], "ingress", [keys.alive(user, "*")] if user != OPERATOR else [])
        if g.watch_alive:
            allow("watch", ["declare_liveliness_subscriber", "liveliness_query"], "ingress", [keys.alive()])
            allow("watch-tokens", ["liveliness_token"], "egress", [keys.alive()])
        policies.append({"id": user, "rules": ids, "subjects": [user]})
    subjects = [{"id": p["id"], "usernames": [p["id"]]} for p in policies]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


@dataclass
class Profile:
    """The files of one secured deployment."""

    directory: Path
    passwords: dict[str, str] = field(default_factory=dict)

    @property
    def acl_file(self) -> Path:
        return self.directory / "acl.json5"

    @property
    def users_file(self) -> Path:
        return self.directory / "users.txt"

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    @property
    def router_cert(self) -> Path:
        return self.directory / "router.pem"

    @property
    def router_key(self) -> Path:
        return self.directory / "router-key.pem"

    def router_env(self) -> dict[str, str]:
        """The router's TOKENSTEER_ZENOH__* settings: TLS listener, the user dictionary, the ACL."""
        return {"TOKENSTEER_ZENOH__ACL_FILE": str(self.acl_file), "TOKENSTEER_ZENOH__USRPWD_DICTIONARY_FILE": str(self.users_file),
                "TOKENSTEER_ZENOH__TLS_CERT": str(self.router_cert), "TOKENSTEER_ZENOH__TLS_KEY": str(self.router_key),
                "TOKENSTEER_ZENOH__TLS_ROOT_CA": str(self.ca)}

    def client_env(self, user: str) -> dict[str, str]:
        """A client's settings: log in as `user`, trust only this deployment's CA."""
        return {"TOKENSTEER_ZENOH__USRPWD_USER": user, "TOKENSTEER_ZENOH__USRPWD_PASSWORD": self.passwords[user],
                "TOKENSTEER_ZENOH__TLS_ROOT_CA": str(self.ca)}

    def client_settings(self, user: str, connect: list[str]):
        """ZenohSettings of a client logged in as `user`."""
        from tokensteer_proto.settings import ZenohSettings

        return ZenohSettings(mode="client", connect=connect, usrpwd_user=user, usrpwd_password=self.passwords[user],
                             tls_root_ca=self.ca)

    @classmethod
    def load(cls, directory: Path) -> "Profile":
        """Read back a profile written by `write_profile` (the operator's tools need its passwords)."""
        passwords = dict(line.split(":", 1) for line in (directory / "users.txt").read_text().splitlines() if ":" in line)
        return cls(directory, passwords)


def zenohd_config(keys: Keys, mount: str = "/secure") -> dict:
    """The `eclipse/zenoh` router's config for compose.secure.yaml (the profile mounted at `mount`)."""
    return {
        "mode": "router",
        "listen": {"endpoints": ["tls/0.0.0.0:7447"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "auth": {"usrpwd": {"dictionary_file": f"{mount}/users.txt"}},
            "link": {"tls": {"listen_certificate": f"{mount}/router.pem", "listen_private_key": f"{mount}/router-key.pem",
                             "root_ca_certificate": f"{mount}/ca.pem"}},
        },
        "access_control": acl(keys),
    }


def _openssl(*args: str | Path) -> None:
    result = subprocess.run(["openssl", *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {result.stderr.strip()[-500:]}")


def make_certificates(directory: Path, hosts: Iterable[str] = ()) -> None:
    """A private CA and a router certificate signed by it (for `localhost`, `127.0.0.1`, `router`, `hosts`)."""
    d = directory
    names = ["localhost", "router", *hosts]
    san = ",".join([f"DNS:{n}" for n in names if not n.replace(".", "").isdigit()] +
                   ["IP:127.0.0.1", *[f"IP:{n}" for n in names if n.replace(".", "").isdigit()]])
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "825", "-subj", "/CN=tokensteer-ca",
             "-keyout", d / "ca-key.pem", "-out", d / "ca.pem")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=router", "-keyout", d / "router-key.pem",
             "-out", d / "router.csr")
    (d / "router.ext").write_text(f"subjectAltName={san}\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
                                  "extendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", d / "router.csr", "-CA", d / "ca.pem", "-CAkey", d / "ca-key.pem", "-CAcreateserial",
             "-days", "825", "-extfile", d / "router.ext", "-out", d / "router.pem")
    for leftover in ("router.csr", "router.ext", "ca.srl"):
        (d / leftover).unlink(missing_ok=True)


def write_profile(directory: Path, keys: Keys, hosts: Iterable[str] = ()) -> Profile:
    """Write a fresh profile (new passwords, new CA) for the deployment in `keys.namespace`."""
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    profile = Profile(directory, {user: secrets.token_urlsafe(24) for user in grants(keys)})
    old = os.umask(0o077)  # passwords and private keys readable by this user only
    try:
        profile.users_file.write_text("".join(f"{u}:{p}\n" for u, p in profile.passwords.items()))
        profile.acl_file.write_text(json.dumps(acl(keys), indent=2))
        for user in profile.passwords:
            (directory / f"{user}.env").write_text("".join(f"{k}={v}\n" for k, v in profile.client_env(user).items()))
        (directory / "router.json5").write_text(json.dumps(zenohd_config(keys), indent=2))
        make_certificates(directory, hosts)
    finally:
        os.umask(old)
    return profile
