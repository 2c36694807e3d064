"""The one percentile helper (pbvic.stats): what every bench and report figure means."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pbvic.stats import percentile_key, percentiles


def test_keys_and_values_are_numpys_linear_percentiles():
    x = np.arange(1001, dtype=float)
    d = percentiles(x, (50, 90, 99, 99.9), with_max=True)
    assert d == {"p50": 500.0, "p90": 900.0, "p99": 990.0, "p999": pytest.approx(999.0), "max": 1000.0, "n": 1001}


def test_scale_prefix_rounding_and_count():
    d = percentiles([1000.0, 2000.0, 3000.0], scale=1e-3, prefix="cpu_", digits=1, with_n=False)
    assert d == {"cpu_p50": 2.0, "cpu_p99": 3.0}  # 2.98 rounded


def test_no_finite_sample_gives_none_not_nan():
    for empty in ([], [math.nan, math.inf]):
        d = percentiles(empty, (50, 99.9), with_max=True)
        assert d == {"p50": None, "p999": None, "max": None, "n": 0}


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), max_size=200))
def test_any_samples_give_ordered_finite_figures_of_the_finite_ones(xs):
    d = percentiles(xs, (50, 99), with_max=True)
    finite = [x for x in xs if math.isfinite(x)]
    assert d["n"] == len(finite)
    if finite:
        assert min(finite) <= d["p50"] <= d["p99"] <= d["max"] == max(finite)


def test_percentile_key():
    assert [percentile_key(p) for p in (50, 90, 99, 99.9, 99.99)] == ["p50", "p90", "p99", "p999", "p9999"]
