import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from assets.windows.stats import ALPHA, Q_HIGH, Q_LOW, DimSketch, FeatureSketch, Normalizer, merge_all, merge_moments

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
@given(
    arrays(np.float64, st.tuples(st.integers(1, 40), st.integers(1, 3)), elements=finite),
    arrays(np.float64, st.tuples(st.integers(1, 40), st.integers(1, 3)), elements=st.floats(-1, 1)),
)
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


# --- numerically stable moments ----------------------------------------------------------------------
def _offset_values(n: int = 20_000) -> np.ndarray:
    rng = np.random.default_rng(7)
    return 1e9 + rng.normal(0.0, 0.01, n)  # variance 1e-4 on a mean of 1e9


def test_variance_keeps_its_digits_on_a_large_offset():
    x = _offset_values()
    true_var = float(np.var(x))
    assert true_var == pytest.approx(1e-4, rel=0.05)
    # The textbook E[x^2] - E[x]^2 loses every digit: x^2 ~ 1e18, whose spacing (128) dwarfs 1e-4.
    naive = float(np.mean(x * x) - np.mean(x) ** 2)
    assert abs(naive - true_var) > 1.0
    d = DimSketch()
    d.add(x)
    assert d.variance == pytest.approx(true_var, rel=1e-9)
    assert d.std == pytest.approx(float(np.std(x)), rel=1e-9)
    assert d.mean == pytest.approx(float(np.mean(x)), rel=1e-15)


def test_many_small_chunks_merge_to_the_one_pass_statistics():
    x = _offset_values()
    one = DimSketch()
    one.add(x)
    chunks = [FeatureSketch.of(x[i : i + 7, None]) for i in range(0, x.size, 7)]
    merged = merge_all(chunks).dims[0]
    assert merged.count == x.size
    # Each chunk's mean near 1e9 is only representable to ~1e-7, so the differences of means that
    # the merge uses carry that error: ~1e-6 relative in the variance over thousands of merges,
    # against a factor 1e4 for the naive sums.
    assert merged.variance == pytest.approx(float(np.var(x)), rel=1e-5)
    assert merged.mean == pytest.approx(one.mean, rel=1e-15)
    big = merge_all([FeatureSketch.of(x[i : i + 2000, None]) for i in range(0, x.size, 2000)]).dims[0]
    assert big.variance == pytest.approx(float(np.var(x)), rel=1e-6)
    # The same through the stored form of every chunk (what build_stats merges).
    again = merge_all([FeatureSketch.from_dict(c.to_dict()) for c in chunks]).dims[0]
    assert again.variance == merged.variance
    # Adding in pieces to one sketch is the same update.
    step = DimSketch()
    for i in range(0, x.size, 1000):
        step.add(x[i : i + 1000])
    assert step.variance == pytest.approx(float(np.var(x)), rel=1e-6)


def test_merge_moments_exact_small_case_and_empty_sides():
    a, b = np.array([1.0, 2.0, 3.0]), np.array([10.0])
    n, mean, m2 = merge_moments((3, 2.0, 2.0), (1, 10.0, 0.0))
    both = np.concatenate([a, b])
    assert (n, mean, m2) == (4, 4.0, pytest.approx(float(np.sum((both - both.mean()) ** 2))))
    assert m2 == pytest.approx(50.0)  # 2 + 0 + 8^2 * 3 * 1 / 4
    assert merge_moments((0, 0.0, 0.0), (2, 5.0, 1.0)) == (2, 5.0, 1.0)
    assert merge_moments((2, 5.0, 1.0), (0, 0.0, 0.0)) == (2, 5.0, 1.0)
    assert merge_moments((1, 0.0, 0.0), (3, 4.0, 0.0)) == (4, 3.0, 12.0)  # mean moves by 3/4 of the gap


def test_empty_sketch_reads_nan_and_merges_as_identity():
    e = DimSketch()
    assert math.isnan(e.mean) and math.isnan(e.std) and math.isnan(e.variance) and math.isnan(e.quantile(0.5))
    e.add(np.array([np.nan, np.inf, -np.inf]))
    assert e.count == 0 and e.min == math.inf and e.max == -math.inf
    d = DimSketch()
    d.add(np.array([2.0, 4.0]))
    assert d.merge(DimSketch()) == d and DimSketch().merge(d) == d
    assert (d.mean, d.variance, d.std, d.min, d.max) == (3.0, 1.0, 1.0, 2.0, 4.0)


def test_stored_form_and_legacy_sums():
    d = DimSketch()
    d.add(np.array([1.0, -1.0, 1.0, 0.0]))
    stored = d.to_dict()
    assert stored == {
        "count": 4,
        "mean": 0.25,
        "m2": pytest.approx(2.75),
        "min": -1.0,
        "max": 1.0,
        "zeros": 1,
        "pos": {"0": 2},
        "neg": {"0": 1},
    }
    assert DimSketch.from_dict(stored) == d
    # Sketches written before the switch carried raw sums: they still load, to the same moments.
    legacy = {"count": 3, "sum": 6.0, "sum_sq": 14.0, "min": 1.0, "max": 3.0, "zeros": 0, "pos": {"1": 3}, "neg": {}}
    old = DimSketch.from_dict(legacy)
    assert (old.count, old.mean, old.m2, old.variance) == (3, 2.0, 2.0, pytest.approx(2 / 3))
    assert old.pos == {1: 3} and old.neg == {}
    empty = DimSketch.from_dict(
        {"count": 0, "sum": 0.0, "sum_sq": 0.0, "min": math.inf, "max": -math.inf, "zeros": 0, "pos": {}, "neg": {}}
    )
    assert empty.count == 0 and math.isnan(empty.mean)


def test_equality_tolerance_and_every_field_counts():
    d = DimSketch()
    d.add(np.array([1.0, 2.0, -3.0, 0.0, 4.0]))
    same = DimSketch.from_dict(d.to_dict())
    assert same == d and d != "sketch"
    close = DimSketch.from_dict({**d.to_dict(), "m2": d.m2 * (1 + 1e-11), "mean": d.mean_value * (1 + 1e-11)})
    assert close == d
    for key, value in [
        ("count", 6),
        ("zeros", 2),
        ("min", -3.5),
        ("max", 2.5),
        ("pos", {"0": 9}),
        ("neg", {}),
        ("mean", d.mean_value * (1 + 1e-7)),
        ("m2", d.m2 * (1 + 1e-7)),
    ]:
        assert DimSketch.from_dict({**d.to_dict(), key: value}) != d, key
    zero = DimSketch(count=1)
    assert DimSketch(count=1, mean_value=5e-10) == zero and DimSketch(count=1, mean_value=2e-9) != zero
    assert DimSketch(count=1, m2=5e-10) == zero and DimSketch(count=1, m2=2e-9) != zero


# --- quantile buckets and their boundaries ------------------------------------------------------------
def test_near_zero_values_count_as_zero():
    d = DimSketch()
    d.add(np.array([0.5e-9, -0.5e-9, 2e-9, -2e-9, 0.0]))
    assert d.zeros == 3 and sum(d.pos.values()) == 1 and sum(d.neg.values()) == 1


def test_quantile_rank_is_strict():
    d = DimSketch()
    d.add(np.array([-2.0, 0.0, 3.0]))
    assert d.quantile(0.0) == pytest.approx(-2.0, rel=ALPHA)
    assert d.quantile(0.5) == 0.0  # rank 1: past the one negative value, on the zero
    assert d.quantile(0.49) == pytest.approx(-2.0, rel=ALPHA)
    assert d.quantile(1.0) == pytest.approx(3.0, rel=ALPHA)
    assert d.quantile(2.0) == 3.0  # past every bucket: the maximum
    pos = DimSketch()
    pos.add(np.array([1.0, 10.0, 100.0]))
    assert [pos.quantile(q) for q in (0.0, 0.5, 1.0)] == [
        pytest.approx(1.0, rel=ALPHA),
        pytest.approx(10.0, rel=ALPHA),
        pytest.approx(100.0, rel=ALPHA),
    ]
    assert pos.quantile(0.49) == pytest.approx(1.0, rel=ALPHA) and pos.quantile(0.51) == pytest.approx(10.0, rel=ALPHA)


def test_quantiles_are_clipped_to_the_observed_range():
    d = DimSketch()
    d.add(np.full(5, 1.7))
    assert d.quantile(0.0) == 1.7 and d.quantile(0.99) == 1.7
    n = DimSketch()
    n.add(np.full(5, -1.7))
    assert n.quantile(0.01) == -1.7 and n.quantile(1.0) == -1.7
    mixed = DimSketch()
    mixed.add(np.array([-5.0, -1.0, 2.0]))
    assert mixed.quantile(0.5) == pytest.approx(-1.0, rel=ALPHA)  # the order of negative buckets is by size


def test_summary_keys_and_quantile_levels():
    assert (Q_LOW, Q_HIGH) == (0.01, 0.99)
    x = np.column_stack([np.arange(101.0), -np.arange(101.0)])
    s = FeatureSketch.of(x).summary()
    assert list(s) == ["count", "mean", "std", "min", "max", "q01", "q99"]
    assert s["count"] == [101, 101] and s["mean"] == [50.0, -50.0]
    assert s["std"] == [pytest.approx(np.std(np.arange(101.0)))] * 2
    assert (s["min"], s["max"]) == ([0.0, -100.0], [100.0, 0.0])
    assert s["q01"][0] == pytest.approx(1.0, rel=ALPHA) and s["q99"][0] == pytest.approx(99.0, rel=ALPHA)
    assert s["q01"][1] == pytest.approx(-99.0, rel=ALPHA) and s["q99"][1] == pytest.approx(-1.0, rel=ALPHA)
    norm = Normalizer.from_sketch(FeatureSketch.of(x))
    assert norm.low.tolist() == s["q01"] and norm.high.tolist() == s["q99"]


def test_merge_all_needs_a_sketch():
    with pytest.raises(ValueError, match="no sketches to merge"):
        merge_all([])
    one = FeatureSketch.of(np.ones((2, 1)))
    assert merge_all([one]) is one


# --- normalizer boundaries ----------------------------------------------------------------------------------
def test_normalizer_span_threshold_and_clipping():
    norm = Normalizer(np.array([0.0, 0.0, -1.0]), np.array([1e-12, 2e-12, 3.0]))
    y = norm.normalize(np.array([[1e-12, 2e-12, 3.0], [0.0, 0.0, -1.0], [5.0, 1e-12, 1.0], [-5.0, -5.0, 7.0]]))
    # A span of exactly 1e-12 is constant (0); just above it the dimension normalises.
    np.testing.assert_allclose(y, [[0, 1, 1], [0, -1, -1], [0, 0, 0], [0, -1, 1]], atol=1e-9)
    back = norm.unnormalize(np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [3.0, -3.0, 0.5]]))
    np.testing.assert_allclose(back, [[0, 0, -1], [1e-12, 2e-12, 3], [5e-13, 1e-12, 1], [1e-12, 0, 2]], atol=1e-15)
    np.testing.assert_allclose(norm.span, [1e-12, 2e-12, 4.0])


def test_bucket_representatives_below_the_value_are_clipped_to_the_range():
    # 1.0 sits on a bucket edge whose representative is 2 / (1 + GAMMA) < 1: the clip restores it.
    for v in (1.0, -1.0):
        d = DimSketch()
        d.add(np.full(3, v))
        assert d.quantile(0.0) == v and d.quantile(1.0) == v


def test_legacy_sums_with_a_small_spread():
    old = DimSketch.from_dict(
        {"count": 2, "sum": 3.0, "sum_sq": 5.0, "min": 1.0, "max": 2.0, "zeros": 0, "pos": {}, "neg": {}}
    )
    assert (old.mean, old.m2) == (1.5, 0.5)


def test_merge_all_equals_merging_one_after_the_other_and_leaves_its_inputs():
    rng = np.random.default_rng(4)
    parts = [FeatureSketch.of(rng.normal(size=(50, 2)) * (i + 1)) for i in range(6)]
    before = [p.to_dict() for p in parts]
    chained = parts[0]
    for p in parts[1:]:
        chained = chained.merge(p)
    assert merge_all(parts).to_dict() == chained.to_dict()
    assert [p.to_dict() for p in parts] == before
    with pytest.raises(ValueError, match="width 2 and 1"):
        merge_all([parts[0], FeatureSketch.of(np.zeros((3, 1)))])
