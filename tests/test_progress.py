"""Progress of long fit / replay runs (magsphere/progress.py)."""

from __future__ import annotations

import io

import numpy as np

from magsphere.cli import main
from magsphere.csvlog import LogStats
from magsphere.progress import LINE_PERIOD_S, REDRAW_S, Progress


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_bar_on_a_terminal_is_redrawn_in_place_and_cleared():
    st = LogStats("x", size=1000)
    out, clock = _Tty(), _Clock()
    p = Progress("fit", st, "auto", stream=out, clock=clock)
    assert p.enabled
    st.position, st.rows_used = 250, 5000
    clock.t = REDRAW_S / 2
    p.update()
    assert out.getvalue() == ""  # not before the redraw period
    clock.t = REDRAW_S * 1.5
    p.update()
    text = out.getvalue()
    assert text.startswith("\rfit: [") and "25.0%" in text and "5000 samples" in text
    assert "s left" in text and "\n" not in text  # in place, no scrolling
    p.close()
    assert out.getvalue().endswith("\r\x1b[K")  # the bar is wiped before the summary


def test_quiet_when_not_a_terminal_unless_asked():
    st = LogStats("x", size=1000)
    out, clock = io.StringIO(), _Clock()
    p = Progress("replay", st, "auto", stream=out, clock=clock)
    clock.t = 100.0
    p.update()
    p.close()
    assert out.getvalue() == ""
    p = Progress("replay", st, "always", stream=out, clock=clock)
    st.position = 1000
    clock.t = 100.0 + LINE_PERIOD_S * 1.5
    p.update()
    p.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 2 and all("100.0%" in ln for ln in lines)  # lines, and the last
    assert "\r" not in out.getvalue()
    p = Progress("fit", st, "never", stream=_Tty(), clock=clock)
    assert not p.enabled


def test_cli_is_quiet_when_piped_and_prints_progress_lines_when_asked(capsys, tmp_path):
    from magsphere.sim import Distortion, tumble

    rng = np.random.default_rng(5)
    rec = tumble(800, rng, field_strength=50.0, distortion=Distortion.random(rng, 50.0))
    p = tmp_path / "log.csv"
    np.savetxt(p, np.column_stack([np.arange(800) * 0.02, rec.raw]), delimiter=",",
               header="t,mx,my,mz", comments="", fmt="%.17g")
    assert main(["fit", str(p), "--field-strength", "50"]) == 0
    err = capsys.readouterr().err
    assert "fit: [" not in err and "\r" not in err  # stderr is not a terminal here
    assert " samples/s)" in err  # the closing summary: time and rate
    assert main(["fit", str(p), "--field-strength", "50", "--progress", "always"]) == 0
    err = capsys.readouterr().err
    assert "fit: [" in err and "100.0%" in err
