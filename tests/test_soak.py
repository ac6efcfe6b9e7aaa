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
    # headings on undisturbed samples stay good; none of them is withheld or refused
    assert fig["published_clean_max_deg"] < 5.0
    assert fig["undisturbed_without_heading"] == 0
    assert set(fig["refused_by_checks"]) <= {"heading_withheld_field", "mag_implausible"}


def test_short_soak_through_the_service_gives_the_same_figures():
    a = soak(0.05, seed=5, out=io.StringIO())
    b = soak(0.05, seed=5, out=io.StringIO(), service=True)  # JSON frames, Service.process
    assert b["exceptions"] == 0 and b["service_dropped"] == {}
    assert b["service_used_frames"] == 2 * (b["samples"] + 3000)  # accel + mag, figure-8 too
    for k in ("headings_published", "err_end_deg", "published_clean_rms_deg",
              "disturbed_answered", "refused_by_checks"):
        assert a[k] == b[k], k
