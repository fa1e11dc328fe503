"""The service runtime in one process: handlers, rejections, error isolation, queries, settings."""

import threading
import time

import numpy as np
import pytest
import zenoh

from tokensteer_proto import codec
from tokensteer_proto.errors import IntentError
from tokensteer_proto.messages import DirectionIntent, NormStats, PolicySpec
from tokensteer_proto.runtime import QueryError, Service
from tokensteer_proto.settings import ServiceSettings, ZenohSettings
from tokensteer_proto.testing import LAG_S, peer_settings, unique_namespace, wait_until


class Recorder(Service):
    name = "recorder"

    def setup(self) -> None:
        self.seen: list[DirectionIntent] = []
        self.subscribe(self.keys.intent_direction, DirectionIntent, self.on_intent, fifo=True)
        self.serve(self.keys.policy_spec, None, self.spec)

    def on_intent(self, msg: DirectionIntent) -> None:
        if msg.source == "refuse":
            raise IntentError("refused on purpose")
        if msg.source == "crash":
            raise RuntimeError("a bug")
        self.seen.append(msg)

    def spec(self) -> PolicySpec:
        if not self.seen:
            raise IntentError("no intent yet")
        return self.message(PolicySpec, spec_version="s", horizon=10, action_dim=8, normalization="quantile",
                            stats=NormStats(q01=-np.ones(8), q99=np.ones(8)), tokenizer_files={})


def test_handlers_rejections_and_errors_never_stop_the_service():
    ns = unique_namespace()
    with Recorder(peer_settings(ns, "a")) as rec:
        with Service(peer_settings(ns, "b", listen=False, connect=rec.listen_locators())) as peer:
            # its token seen: its queryable and subscriptions are known here (they come before it)
            assert wait_until(lambda: any(True for _ in peer.session.liveliness().get(rec.keys.alive("recorder"), timeout=0.5)))
            with pytest.raises(QueryError, match="no intent yet"):
                peer.query(peer.keys.policy_spec, None, PolicySpec, timeout_s=2.0)
            for source in ("refuse", "crash", "ok"):
                peer.publish(peer.keys.intent_direction, peer.message(DirectionIntent, active=False, source=source))
            peer.session.put(peer.keys.intent_direction, b"\x00\x01garbage")
            peer.session.put(peer.keys.intent_direction, codec.encode(peer.message(DirectionIntent, active=False, source="ok")))
            assert wait_until(lambda: len(rec.seen) == 2)
            counters = rec.counters.snapshot()
            assert counters["rejected"] == 1 and counters["errors"] == 1 and counters["refused"] >= 2
            assert peer.query(peer.keys.policy_spec, None, PolicySpec, timeout_s=2.0).horizon == 10


class Failing(Service):
    """Serves a spec whose handler fails in every way a handler can."""

    name = "failing"

    def setup(self) -> None:
        self.serve(self.keys.policy_spec, None, self.spec)
        self.serve(self.keys.policy_infer, DirectionIntent, self.infer)
        self.calls = 0
        self.gate = threading.Event()
        """Cleared, `infer` waits for it: a flood sent meanwhile finds the service busy however fast it is."""
        self.gate.set()

    def infer(self, req: DirectionIntent) -> DirectionIntent:
        self.gate.wait(LAG_S)
        return req

    def spec(self) -> PolicySpec:
        self.calls += 1
        raise (RuntimeError("a bug in the handler") if self.calls % 2 else IntentError("refused on purpose"))


def _connected(svc: Service, peer: Service) -> bool:
    return wait_until(lambda: any(True for _ in peer.session.liveliness().get(svc.keys.alive(svc.name), timeout=0.5)))


def test_every_failed_query_gets_a_typed_error_reply():
    ns = unique_namespace()
    with Failing(peer_settings(ns, "a")) as svc:
        with Service(peer_settings(ns, "b", listen=False, connect=svc.listen_locators())) as peer:
            assert _connected(svc, peer)
            with pytest.raises(QueryError, match="RuntimeError: a bug in the handler"):
                peer.query(peer.keys.policy_spec, None, PolicySpec, timeout_s=2.0)
            with pytest.raises(QueryError, match="IntentError: refused on purpose"):
                peer.query(peer.keys.policy_spec, None, PolicySpec, timeout_s=2.0)
            with pytest.raises(QueryError, match="DecodeError: .*takes no payload"):
                peer.query(peer.keys.policy_spec, peer.message(DirectionIntent, active=False, source="x"), PolicySpec, timeout_s=2.0)
            with pytest.raises(QueryError, match="DecodeError: .*needs a DirectionIntent"):
                peer.query(peer.keys.policy_infer, None, DirectionIntent, timeout_s=2.0)
            counters = svc.counters.snapshot()
            assert counters["errors"] == 1 and counters["refused"] == 1 and counters["rejected"] == 2


def test_a_query_flood_is_answered_busy_never_silently_dropped():
    """More queries than the service queues: the excess is answered BusyError (or, past the refusal
    queue, counted unanswered and left to the caller's deadline); none is lost silently."""
    ns = unique_namespace()
    with Failing(peer_settings(ns, "a")) as svc:
        with Service(peer_settings(ns, "b", listen=False, connect=svc.listen_locators())) as peer:
            assert _connected(svc, peer)
            answers: list[str] = []
            closed: list[int] = []
            request = codec.encode(peer.message(DirectionIntent, active=False, source="flood"))
            handler = zenoh.handlers.Callback(
                lambda r: answers.append("ok" if r.ok is not None else r.err.payload.to_string()), lambda: closed.append(1))
            n = 600
            svc.gate.clear()  # the first query holds the handler until all are sent
            for _ in range(n):
                peer.session.get(peer.keys.policy_infer, handler, payload=request, timeout=60.0)
            svc.gate.set()
            assert wait_until(lambda: len(closed) == n, timeout_s=70.0)
            busy = [a for a in answers if a != "ok"]
            counters = svc.counters.snapshot()
            assert busy and all(a.startswith("BusyError:") for a in busy)
            assert counters["busy"] == len(busy)
            # past the queue and the refusals waiting for their reply, a query goes unanswered, but counted
            assert len(answers) + counters.get("unanswered", 0) == n


def test_query_without_server_raises():
    with Service(peer_settings(unique_namespace(), "solo")) as svc:
        with pytest.raises(QueryError, match="no answer"):
            svc.query(svc.keys.policy_spec, None, PolicySpec, timeout_s=0.3)


def test_settings_from_environment(monkeypatch):
    monkeypatch.setenv("TOKENSTEER_NAMESPACE", "lab-2")
    monkeypatch.setenv("TOKENSTEER_ZENOH__MODE", "client")
    monkeypatch.setenv("TOKENSTEER_ZENOH__CONNECT", '["tcp/127.0.0.1:7447"]')
    monkeypatch.setenv("TOKENSTEER_ZENOH__LEASE_MS", "2500")
    settings = ServiceSettings()
    assert settings.keys.prefix == "lab-2/tokensteer/v1"
    assert settings.zenoh.connect == ["tcp/127.0.0.1:7447"] and settings.zenoh.lease_ms == 2500
    settings.zenoh.to_config()


@pytest.mark.parametrize("bad", [
    {"mode": "client"},  # a client needs a router
    {"acl_file": "/nonexistent/acl.json5"},
    {"usrpwd_user": "alice"},  # password missing
    {"lease_ms": 5},
])
def test_bad_zenoh_settings_are_rejected(bad):
    with pytest.raises(ValueError):
        ZenohSettings(**bad)


def test_bad_namespace_is_rejected():
    with pytest.raises(ValueError):
        ServiceSettings(namespace="a/b")


class Slow(Service):
    """A handler that takes 0.2 s; queries that waited more than 0.1 s for their turn are not handled."""

    name = "slow"

    def setup(self) -> None:
        self.handled = 0
        self.serve(self.keys.policy_infer, DirectionIntent, self.infer, max_wait_s=0.1)

    def infer(self, req: DirectionIntent) -> DirectionIntent:
        self.handled += 1
        time.sleep(0.2)
        return req


def test_queries_that_waited_too_long_are_answered_stale_not_handled():
    ns = unique_namespace()
    with Slow(peer_settings(ns, "a")) as svc:
        with Service(peer_settings(ns, "b", listen=False, connect=svc.listen_locators())) as peer:
            assert _connected(svc, peer)
            answers: list[str] = []
            closed: list[int] = []
            request = codec.encode(peer.message(DirectionIntent, active=False, source="burst"))
            handler = zenoh.handlers.Callback(
                lambda r: answers.append("ok" if r.ok is not None else r.err.payload.to_string()), lambda: closed.append(1))
            for _ in range(4):  # at once: the first is handled, the rest wait 0.2 s behind it
                peer.session.get(peer.keys.policy_infer, handler, payload=request, timeout=10.0)
            assert wait_until(lambda: len(closed) == 4, timeout_s=10.0)
            assert answers.count("ok") == 1 and len(answers) == 4, answers
            assert all(a.startswith("StaleError: waited") for a in answers if a != "ok")
            assert svc.handled == 1 and svc.counters.snapshot()["stale_queries"] == 3
            peer.query(peer.keys.policy_infer, peer.message(DirectionIntent, active=False, source="later"), DirectionIntent,
                       timeout_s=5.0)  # an idle service handles the next one as usual
            assert svc.handled == 2


def test_a_latest_wins_inbox_counts_every_message_replaced_before_anyone_read_it():
    """Replaced while still raw, or decoded (by an `age()` check) and then replaced: both are
    `superseded`; a message `latest()` handed out is not."""
    import threading

    from tokensteer_proto.runtime import Counters, Inbox

    counters = Counters()
    inbox = Inbox("k", DirectionIntent, False, counters, lambda key, exc: None, threading.Event())

    def intent(seq: int) -> bytes:
        return codec.encode(DirectionIntent(stamp=1.0, seq=seq, sender="t", active=False, source="t"))

    inbox.push(intent(1))
    inbox.push(intent(2))  # 1 replaced raw
    inbox.age()  # 2 decoded, not read
    inbox.push(intent(3))
    inbox.decode_pending()  # 2 replaced after decoding
    assert counters.snapshot()["superseded"] == 2
    assert inbox.latest().seq == 3  # read
    inbox.push(intent(4))
    inbox.decode_pending()
    assert counters.snapshot()["superseded"] == 2 and inbox.latest().seq == 4


class Deferred(Service):
    """Answers an intent query later: on the second query, both (the second first); a refusal at once."""

    name = "deferred"

    def setup(self) -> None:
        self.held: list = []
        self.serve(self.keys.policy_spec, DirectionIntent, self.on_query, deferred=True)

    def on_query(self, msg: DirectionIntent, pending) -> None:
        if msg.source == "refuse":
            raise IntentError("refused on purpose")
        self.held.append((msg, pending))
        self.wake_in(0.01)

    def poll(self) -> None:
        if len(self.held) == 2:
            for msg, pending in reversed(self.held):
                pending.reply(self.message(PolicySpec, spec_version=msg.source, horizon=10, action_dim=8, normalization="quantile",
                                           stats=NormStats(q01=-np.ones(8), q99=np.ones(8)), tokenizer_files={}))
                pending.fail(IntentError("a second answer is ignored"))
            self.held.clear()


def test_a_deferred_query_is_answered_when_the_service_replies_and_a_refusal_at_once():
    ns = unique_namespace()
    with Deferred(peer_settings(ns, "a")) as svc:
        with zenoh.open(ZenohSettings(connect=svc.listen_locators()).to_config()) as client:
            def ask(source: str):
                return client.get(svc.keys.policy_spec, payload=codec.encode(DirectionIntent.now("t", 1, active=False, source=source)),
                                  timeout=5.0)
            refused = next(iter(ask("refuse")))
            assert refused.ok is None and refused.err.payload.to_bytes().decode() == "IntentError: refused on purpose"
            first = ask("first")
            wait_until(lambda: len(svc.held) == 1, message="the first query never reached the service")  # held, not answered
            second = ask("second")
            got = [codec.decode(next(iter(h)).ok.payload.to_bytes(), PolicySpec).spec_version for h in (first, second)]
            assert got == ["first", "second"] and svc.counters.snapshot()["replies"] == 2
    with pytest.raises(ValueError, match="takes a request"):
        with Deferred(peer_settings(unique_namespace(), "b")) as bad:
            bad.serve(bad.keys.policy_trace, None, bad.on_query, deferred=True)


class Counting(Service):
    """Answers each query with how many intents it has taken in (polled, as the policy takes steering)."""

    name = "counting"

    def setup(self) -> None:
        self.intents = self.subscribe(self.keys.intent_direction, DirectionIntent, fifo=True)
        self.taken = 0
        self.serve(self.keys.policy_infer, DirectionIntent, self.answer)

    def answer(self, req: DirectionIntent) -> DirectionIntent:
        self.taken += len(self.intents.drain())
        return self.message(DirectionIntent, active=False, source=str(self.taken))


def test_a_query_sees_every_message_its_asker_put_before_it():
    """Zenoh delivers one sender's put and query in order; the runtime must not reorder them (its
    callbacks run on Zenoh's receive thread, not one Python thread per callback): a policy's decode
    must see the steering tokens put before its query."""
    ns = unique_namespace()
    with Counting(peer_settings(ns, "a")) as svc:
        with Service(peer_settings(ns, "b", listen=False, connect=svc.listen_locators())) as peer:
            assert _connected(svc, peer)
            for n in range(1, 201):
                peer.publish(peer.keys.intent_direction, peer.message(DirectionIntent, active=False, source="x"))
                answer = peer.query(peer.keys.policy_infer, peer.message(DirectionIntent, active=False, source="q"),
                                    DirectionIntent, timeout_s=10.0)
                assert answer.source == str(n), f"query {n} saw {answer.source} of the {n} messages put before it"


def test_robot_keys_are_each_robots_own_and_shared_keys_are_not():
    from tokensteer_proto.keys import Keys

    one, two = Keys("lab"), Keys("lab", "arm-2")
    assert one.robot == "0" and one.robot_state == "lab/tokensteer/v1/robot/0/sim/state"
    assert two.robot_state == "lab/tokensteer/v1/robot/arm-2/sim/state" and two.for_robot("0") == one
    assert one.policy_spec == two.policy_spec and one.health() == two.health() and one.launcher == two.launcher
    every = one.every_robot
    assert every.steering_tokens == "lab/tokensteer/v1/robot/*/kinematics/steering"
    assert zenoh.KeyExpr(every.policy_infer).intersects(zenoh.KeyExpr(two.policy_infer))
    assert one.robot_in(two.clock_sync("kinematics")) == "arm-2"
    for bad in ("lab/tokensteer/v1/policy/spec", "other/tokensteer/v1/robot/1/sim/state", "lab/tokensteer/v1/robot/"):
        with pytest.raises(ValueError):
            one.robot_in(bad)
    for robot in ("", "a/b", "*", "x$"):
        with pytest.raises(ValueError):
            ServiceSettings(robot=robot)
