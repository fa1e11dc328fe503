"""A sample that waited in the service's queue past the release timeout never steers (a release always counts)."""

from __future__ import annotations

import time

from tokensteer_intent.plugin import IntentInput
from tokensteer_intent.service import IntentService, IntentSettings
from tokensteer_proto.messages import DirectionIntent, RawIntentSample


def _service() -> tuple[IntentService, list]:
    svc = IntentService(IntentSettings(namespace="backlog", intent_plugins="none"))
    sent: list = []
    svc.publish = lambda key, msg: sent.append(msg)  # type: ignore[method-assign]
    return svc, sent


def test_a_sample_that_waited_past_the_timeout_is_counted_and_does_not_steer():
    svc, sent = _service()
    now = time.time()
    late = now - 2 * svc.settings.filter.timeout_s
    svc._handle("lsl", IntentInput.continuous([1.0, 0.0, 0.0], late), late)
    assert svc.counters.snapshot().get("stale_samples") == 1 and not sent
    svc._handle("lsl", IntentInput.continuous([1.0, 0.0, 0.0], now), time.time())
    assert RawIntentSample in [type(m) for m in sent]  # a fresh one is taken (its dwell has begun)
    assert not any(isinstance(m, DirectionIntent) and m.active for m in sent)
    svc._handle("lsl", IntentInput.release(now + 0.01), late)  # a late release still counts
    assert svc.pipeline.gates["lsl"].state.reason == "released"
