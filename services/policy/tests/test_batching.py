"""The policy service batches across episodes: queries that arrive together or while a batch decodes
share its passes, each reply the chunk its observation gets decoded alone; one episode flooding the
service supersedes only its own queries (`InferBatch` on the fake model; the service over Zenoh on
127.0.0.1 with the tiny π0-FAST)."""

from __future__ import annotations

import queue
import threading
import time

import numpy as np
import pytest
import zenoh

from tokensteer_policy.batching import InferBatch
from tokensteer_policy.decoder import DecodeRequest, decode_request
from tokensteer_policy.engine import PolicyEngine
from tokensteer_policy.service import PolicyService
from tokensteer_policy.settings import PolicySettings
from tokensteer_policy.testing import HashModel, make_obs
from tokensteer_proto import codec
from tokensteer_proto.messages import ActionChunk, DecodeTrace
from tokensteer_proto.settings import ZenohSettings
from tokensteer_proto.testing import unique_namespace

from .test_batch import assert_same
from .test_steering import GRAMMAR, STEER, VOCAB


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def request(obs: str, w: int = 2) -> DecodeRequest:
    return DecodeRequest(obs, STEER, b=0, w=w, max_len=30, constraint=GRAMMAR, force_prefix=True)


def run(batch: InferBatch) -> dict:
    out = {}
    while batch.wait_s() == 0.0:
        out.update(batch.step())
    return out


def test_the_first_query_waits_the_window_and_latecomers_join_the_running_batch():
    clock = Clock()
    model = HashModel(VOCAB, end_bias=-20.0)
    batch = InferBatch(model, window_s=0.005, max_rows=3, clock=clock)
    assert batch.wait_s() is None
    batch.add("a", request("o-a"), "ep-a")
    assert batch.wait_s() == pytest.approx(0.005)
    clock.t += 0.002
    batch.add("b", request("o-b", w=4), "ep-b")
    assert batch.wait_s() == pytest.approx(0.003)  # the window runs from the first query
    batch.add("c", request("o-c", w=0), "ep-c")
    assert batch.wait_s() == 0.0  # max_rows wait: no reason to wait longer
    out = dict(batch.step())
    assert batch.running == 3 and batch.wait_s() == 0.0  # one prefill for the three; running: every pass is due
    batch.add("d", request("o-d"), "ep-d")  # arrives while the batch decodes: it waits for a free row, no window
    out.update(run(batch))
    assert len(batch) == 0 and batch.wait_s() is None
    for key, obs, w in (("a", "o-a", 2), ("b", "o-b", 4), ("c", "o-c", 0), ("d", "o-d", 2)):
        assert_same(decode_request(HashModel(VOCAB, end_bias=-20.0), request(obs, w)), out[key])


def test_an_episode_has_one_decode_in_flight_and_waiting_ones_go_stale():
    clock = Clock()
    batch = InferBatch(HashModel(VOCAB, end_bias=-20.0), window_s=0.0, max_rows=1, max_wait_s=0.3, clock=clock)
    assert batch.add("a1", request("o-a1"), "ep-a") is None
    batch.step()
    assert batch.running == 1
    assert batch.add("a2", request("o-a2"), "ep-a") == "a1"  # the running one is dropped for the newer
    assert batch.add("b1", request("o-b1"), "ep-b") is None
    assert batch.add("a3", request("o-a3"), "ep-a") == "a2"
    clock.t += 0.5
    assert sorted(batch.stale()) == ["a3", "b1"] and len(batch) == 0
    with pytest.raises(IndexError):  # a bad request changes nothing
        batch.add("x", DecodeRequest("o", [VOCAB.fast_size + 3], b=0, w=1), "ep-b")
    assert len(batch) == 0
    with pytest.raises(ValueError, match="window_s"):
        InferBatch(HashModel(VOCAB), window_s=-1.0, max_rows=4)


# ------------------------------------------------------------------ the service over Zenoh (loopback)
@pytest.fixture(scope="module")
def engine(tiny_ckpt):
    return PolicyEngine.from_settings(PolicySettings(backend="checkpoint", checkpoint=tiny_ckpt.root, device="cpu",
                                                     spec_version="spec-a"))


def serve(engine, **kw):
    s = PolicySettings(namespace=unique_namespace(), instance="pol-batch", backend="tiny", steering_enabled=False,
                       infer_max_wait_s=None, zenoh=ZenohSettings(listen=["tcp/127.0.0.1:0"]), **kw)
    return PolicyService(s, engine)


def ask(session: zenoh.Session, key: str, obs, timeout: float = 60.0) -> ActionChunk | str:
    reply = next(iter(session.get(key, payload=codec.encode(obs), timeout=timeout)))
    if reply.ok is None:
        return reply.err.payload.to_bytes().decode()
    return codec.decode(reply.ok.payload.to_bytes(), ActionChunk)


def test_queries_of_many_episodes_decode_together_and_each_gets_its_own_chunk(engine):
    observations = [make_obs(30 + i, episode_id=f"robot-{i}", instruction=("pick", "put the red block left")[i % 2])
                    for i in range(6)]
    expected = [engine.infer(obs) for obs in observations]
    with serve(engine, batch_window_s=0.2, batch_max_rows=8) as svc:
        conf = ZenohSettings(connect=svc.listen_locators()).to_config()
        sessions = [zenoh.open(conf) for _ in observations]  # one session a robot
        traces: queue.Queue[DecodeTrace] = queue.Queue()
        sub = sessions[0].declare_subscriber(svc.keys.policy_trace, lambda s: traces.put(codec.decode(s.payload.to_bytes(), DecodeTrace)))
        try:
            replies: dict[int, ActionChunk | str] = {}
            threads = [threading.Thread(target=lambda i=i: replies.__setitem__(i, ask(sessions[i], svc.keys.policy_infer, observations[i])))
                       for i in range(len(observations))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(90)
            ids = {t.episode_id: t.ids.tolist() for t in (traces.get(timeout=10) for _ in observations)}
        finally:
            sub.undeclare()
            for s in sessions:
                s.close()
        counters = svc.counters.snapshot()
    for i, obs in enumerate(observations):
        chunk = replies[i]
        assert isinstance(chunk, ActionChunk), chunk
        assert (chunk.episode_id, chunk.step) == (obs.episode_id, obs.step)
        assert ids[obs.episode_id] == expected[i].result.fast_ids.tolist()  # the row decoded in the batch is the decode alone
        np.testing.assert_array_equal(chunk.actions, np.clip(expected[i].chunk.actions, -1.0, 1.0))
    # six queries in far fewer passes' worth of prefills: they shared passes (rows per pass > 1)
    assert counters["batch_rows"] > counters["batch_passes"] >= 1


def test_one_episode_flooding_the_service_supersedes_only_its_own_queries(engine):
    with serve(engine, batch_window_s=0.005, batch_max_rows=4) as svc:
        conf = ZenohSettings(connect=svc.listen_locators()).to_config()
        with zenoh.open(conf) as hostile, zenoh.open(conf) as robot:
            key = svc.keys.policy_infer
            answers: list = []
            handlers = [hostile.get(key, payload=codec.encode(make_obs(i, episode_id="flood")), timeout=60.0) for i in range(12)]
            t0 = time.monotonic()
            mine = ask(robot, key, make_obs(99, episode_id="robot-0"))
            took = time.monotonic() - t0
            for h in handlers:
                r = next(iter(h))
                answers.append("ok" if r.ok is not None else r.err.payload.to_bytes().decode())
        counters = svc.counters.snapshot()
    assert isinstance(mine, ActionChunk) and mine.episode_id == "robot-0"
    stale = [a for a in answers if a.startswith("StaleError")]
    assert answers[-1] == "ok" and len(stale) == counters["superseded_queries"] >= 1  # the flood's older queries dropped
    assert all(a == "ok" or "newer observation" in a for a in answers)
    # the robot waited for at most one batch of its own decode, not behind twelve decodes
    solo = time.monotonic()
    engine.infer(make_obs(99, episode_id="robot-0"))
    assert took < 12 * (time.monotonic() - solo)
