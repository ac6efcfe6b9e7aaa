"""CI smoke of benchmarks.fuzz: every decoder, a few hundred mutated cases each,
0 exceptions other than the documented error type (the 10^6-case run is
``python -m benchmarks.fuzz``, docs/benchmarks.md)."""

from __future__ import annotations

from benchmarks import fuzz


def test_fuzz_quick_finds_nothing(capsys):
    code = fuzz.main(["--quick", "--seed", "11"])
    out = capsys.readouterr().out
    assert code == 0, out
    for name in ("wire.binary", "wire.json", "can.dbc", "csv.rows", "config.toml",
                 "record.json", "record.file"):
        assert f"\n{name} " in out  # every decoder was run


def test_the_fuzzer_reports_an_undocumented_exception(tmp_path):
    """The harness itself: a decoder raising something else is a finding."""
    def bad(data, rng):
        if len(data) % 2:
            raise KeyError("boom")
        raise ValueError("documented")

    t = fuzz.Target("demo", [b"abc", b"{}"], bad, (ValueError,))
    res = fuzz.run_target(t, 300, 0)
    assert res.refused > 0 and sum(res.findings.values()) > 0
    assert res.ok + res.refused + sum(res.findings.values()) == 300
