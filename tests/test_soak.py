"""A short soak (the long one is benchmarks/soak.py): no exception, flat memory, no drift."""

from __future__ import annotations

import io

from benchmarks.soak import soak


def test_short_soak_is_stable():
    out = io.StringIO()
    fig = soak(0.25, seed=3, out=out)  # 15 simulated minutes at 50 Hz, bursts and spikes
    assert fig["exceptions"] == 0
    assert fig["rss_end_mb"] - fig["rss_start_mb"] < 20.0
    assert fig["err_end_deg"] <= max(2.0 * fig["err_start_deg"], fig["err_start_deg"] + 0.1)
