"""Action normalisation: formulas, clipping, inverse, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tokensteer_proto.errors import SpecMismatchError
from tokensteer_proto.messages import NormStats, PolicySpec
from tokensteer_proto.normalize import Normalizer

D = 8
Q01 = np.linspace(-1.0, -0.2, D)
Q99 = np.linspace(0.3, 2.0, D)


def test_quantile_formula_and_clip():
    norm = Normalizer("quantile", NormStats(q01=Q01, q99=Q99), D)
    x = np.stack([Q01, Q99, (Q01 + Q99) / 2, Q99 + 10])
    y = norm.normalize(x)
    np.testing.assert_allclose(y[0], -1.0)
    np.testing.assert_allclose(y[1], 1.0)
    np.testing.assert_allclose(y[2], 0.0, atol=1e-12)
    np.testing.assert_allclose(y[3], 1.0)
    assert norm.clipped(x)[3].all() and not norm.clipped(x)[:3].any()
    np.testing.assert_allclose(norm.unnormalize(y[:3]), x[:3])
    free = Normalizer("quantile", NormStats(q01=Q01, q99=Q99), D, clip=False)
    np.testing.assert_allclose(free.normalize(x[3:]), 2 * (x[3:] - Q01) / (Q99 - Q01) - 1)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_inverse_round_trip(seed):
    rng = np.random.default_rng(seed)
    mean, std = rng.normal(size=D), rng.uniform(0.01, 2, size=D)
    x = rng.uniform(Q01, Q99, size=(10, D))
    for mode, stats in (("quantile", NormStats(q01=Q01, q99=Q99)), ("mean_std", NormStats(mean=mean, std=std)),
                        ("identity", NormStats())):
        norm = Normalizer(mode, stats, D)
        np.testing.assert_allclose(norm.unnormalize(norm.normalize(x)), x, atol=1e-9)
    np.testing.assert_allclose(Normalizer("mean_std", NormStats(mean=mean, std=std), D).normalize(x),
                               (x - mean) / (std + 1e-8))


def test_zero_width_quantiles_do_not_divide_by_zero():
    norm = Normalizer("quantile", NormStats(q01=np.zeros(D), q99=np.zeros(D)), D)
    assert np.all(np.isfinite(norm.normalize(np.ones((2, D)))))


def test_errors():
    with pytest.raises(SpecMismatchError):
        Normalizer("quantile", NormStats(mean=np.zeros(D), std=np.ones(D)), D)
    with pytest.raises(SpecMismatchError):
        Normalizer("quantile", NormStats(q01=Q99, q99=Q01), D)
    with pytest.raises(SpecMismatchError):
        Normalizer("minmax", NormStats(), D)  # type: ignore[arg-type]
    with pytest.raises(SpecMismatchError):
        Normalizer("identity", NormStats(), D).normalize(np.zeros((10, D - 1)))


def test_from_spec():
    spec = PolicySpec.now("policy", 0, spec_version="v1", horizon=10, action_dim=D, normalization="quantile",
                          stats=NormStats(q01=Q01, q99=Q99), tokenizer_files={})
    np.testing.assert_allclose(Normalizer.from_spec(spec).normalize(Q99[None]), 1.0)
