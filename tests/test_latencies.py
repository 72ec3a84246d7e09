"""The service's latency figures (companion/service/health.py Latencies): percentiles over the
whole run, whatever its length, within one bucket (2.3 %) of the exact ones."""

from __future__ import annotations

import math

import numpy as np

from companion.service.health import Latencies


def test_percentiles_cover_every_sample_within_a_bucket() -> None:
    rng = np.random.default_rng(1)
    early = rng.exponential(0.05, 5_000)  # a slow start...
    late = rng.exponential(0.0005, 500_000)  # ...then 500,000 fast ones: far past any ring
    lat = Latencies()
    lat.extend(early)
    for chunk in np.array_split(late, 100):
        lat.extend(chunk)
    every = np.concatenate([early, late])
    for q in (50.0, 99.0, 99.9):
        exact = float(np.percentile(every, q, method="inverted_cdf"))
        assert exact <= lat.percentile(q) <= exact * 1.024, q
    assert lat.count == len(every)
    assert lat.max == float(every.max())
    assert lat.percentile(100.0) == lat.max


def test_one_at_a_time_is_the_same_as_many_and_empty_is_nan() -> None:
    values = [0.0002, 0.003, 0.0011, 0.0, 2.5e-7, 150.0, math.inf, math.nan]
    one, many = Latencies(), Latencies()
    for v in values:
        one.add(v)
    many.extend(np.array(values))
    for q in (1.0, 50.0, 90.0):
        assert one.percentile(q) == many.percentile(q)
    assert list(one.samples) == values
    assert math.isnan(Latencies().percentile(50.0))
    assert Latencies().summary_ms()["p99_ms"] is None
