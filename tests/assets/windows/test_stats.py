import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from assets.windows.stats import ALPHA, DimSketch, FeatureSketch, Normalizer, merge_all

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(2, 60), st.integers(1, 4)), elements=finite), st.integers(1, 59))
def test_merged_halves_equal_the_whole(values, cut):
    cut = min(cut, values.shape[0] - 1)
    whole = FeatureSketch.of(values)
    merged = FeatureSketch.of(values[:cut]).merge(FeatureSketch.of(values[cut:]))
    assert merged.dims == whole.dims
    for a, b in zip(merged.summary()["q01"], whole.summary()["q01"]):
        assert a == b
    # Serialization is lossless too.
    assert FeatureSketch.from_dict(merged.to_dict()).dims == whole.dims


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.tuples(st.integers(1, 40), st.integers(1, 3)), elements=finite),
       arrays(np.float64, st.tuples(st.integers(1, 40), st.integers(1, 3)), elements=st.floats(-1, 1)))
def test_normalize_unnormalize_round_trip(data, probe):
    if probe.shape[1] != data.shape[1]:
        probe = np.resize(probe, (probe.shape[0], data.shape[1]))
    norm = Normalizer.from_sketch(FeatureSketch.of(data))
    x = norm.unnormalize(probe)
    y = norm.normalize(x)
    live = norm.span > 1e-12
    np.testing.assert_allclose(y[:, live], probe[:, live], atol=1e-9)
    assert np.all(y[:, ~live] == 0.0)
    # Anything, even far outside the data, maps into [-1, 1].
    z = norm.normalize(data * 10 + 5)
    assert np.all(np.isfinite(z)) and np.all(np.abs(z) <= 1.0)


def test_quantiles_are_accurate_to_alpha():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, 50_000)
    d = DimSketch()
    d.add(x)
    for q in (0.01, 0.25, 0.5, 0.75, 0.99):
        true = np.quantile(x, q, method="lower")
        assert d.quantile(q) == pytest.approx(true, rel=2 * ALPHA, abs=1e-3)
    assert d.mean == pytest.approx(x.mean()) and d.std == pytest.approx(x.std())
    assert d.min == x.min() and d.max == x.max()


def test_merge_is_not_an_envelope_of_quantiles():
    # Two very different episodes: the true q99 of the union is not max(q99_a, q99_b).
    a = FeatureSketch.of(np.linspace(0, 1, 1000)[:, None])
    b = FeatureSketch.of(np.linspace(10, 11, 10)[:, None])
    whole = merge_all([a, b]).summary()
    union = np.concatenate([np.linspace(0, 1, 1000), np.linspace(10, 11, 10)])
    assert whole["q99"][0] == pytest.approx(np.quantile(union, 0.99, method="lower"), rel=0.02)
    assert whole["q99"][0] < 10.0 < max(a.summary()["q99"][0], b.summary()["q99"][0])


def test_nan_is_ignored_and_width_mismatch_is_named():
    d = DimSketch()
    d.add(np.array([1.0, np.nan, 2.0, np.inf]))
    assert d.count == 2
    with pytest.raises(ValueError, match="width 2 and 3"):
        FeatureSketch.of(np.zeros((3, 2))).merge(FeatureSketch.of(np.zeros((3, 3))))
