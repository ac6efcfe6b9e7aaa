"""Tests of magsphere/csvlog.py (log files per CONVENTIONS.md, "Log files (CSV)")."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from magsphere.csvlog import LogData, LogFormatError, LogStats, iter_log, parse_columns, read_log

SHARED = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


def write(tmp_path: pathlib.Path, text: str, name: str = "log.csv") -> pathlib.Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def test_good_file_with_accel(tmp_path):
    p = write(
        tmp_path,
        "t_s,mx,my,mz,ax,ay,az\n"
        "0.0,1,2,3,0,0,-9.81\n"
        "0.1,4,5,6,0.1,0.2,-9.8\n"
        "0.2,7,8,9,0,0,-9.81\n",
    )
    d = read_log(p)
    assert isinstance(d, LogData)
    np.testing.assert_array_equal(d.t_s, [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(d.raw, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(d.accel[1], [0.1, 0.2, -9.8])
    assert d.raw.shape == (3, 3) and d.accel.shape == (3, 3) and d.t_s.shape == (3,)
    assert (d.rows_total, d.rows_skipped, d.skipped_by_reason) == (3, 0, {})
    assert d.first_skipped_lines == () and d.non_monotonic_t == 0
    assert d.samples == 3 and d.source == str(p) and d.time_column == "t_s"
    assert not d.raw.flags.writeable


def test_t_and_t_s_and_no_accel(tmp_path):
    a = read_log(write(tmp_path, "t,mx,my,mz\n1,2,3,4\n", "a.csv"))
    b = read_log(write(tmp_path, "t_s,mx,my,mz\n1,2,3,4\n", "b.csv"))
    for d in (a, b):
        np.testing.assert_array_equal(d.t_s, [1.0])
        np.testing.assert_array_equal(d.raw, [[2.0, 3.0, 4.0]])
        assert d.accel is None
    assert (a.time_column, b.time_column) == ("t", "t_s")
    with pytest.raises(LogFormatError, match="both 't' and 't_s'"):
        read_log(write(tmp_path, "t,t_s,mx,my,mz\n1,1,2,3,4\n", "c.csv"))


def test_extra_columns_ignored_any_order_bom_spaces_case(tmp_path):
    text = "\ufeffseq, MZ ,temp,mx,T,my,note\n7,3,25.5,1,0.5,2,hello\n8,6,25.6,4,0.6,5,\"a, b\"\n"
    d = read_log(write(tmp_path, text))
    np.testing.assert_array_equal(d.t_s, [0.5, 0.6])
    np.testing.assert_array_equal(d.raw, [[1, 2, 3], [4, 5, 6]])
    assert d.rows_skipped == 0
    assert d.columns == ("seq", "MZ", "temp", "mx", "T", "my", "note")


def test_bad_values_counted_and_skipped(tmp_path):
    lines = [
        "t,mx,my,mz",  # line 1
        "0,1,1,1",  # 2 ok
        "1,nan,1,1",  # 3 non_finite
        "2,1,inf,1",  # 4 non_finite
        "3,1,,1",  # 5 missing_value
        "4,1,abc,1",  # 6 non_numeric
        "5,1,1,1",  # 7 ok
        "6,1,1",  # 8 wrong_field_count
        "7,1,1,1,9",  # 9 wrong_field_count
        "",  # 10 blank: not a row
        "8,1,1,-Infinity",  # 11 non_finite
        "NA,1,1,1",  # 12 missing_value
        "9,1,1,1",  # 13 ok
    ]
    d = read_log(write(tmp_path, "\n".join(lines) + "\n"))
    np.testing.assert_array_equal(d.t_s, [0, 5, 9])
    assert d.rows_total == 11
    assert d.rows_skipped == 8
    assert d.skipped_by_reason == {
        "wrong_field_count": 2,
        "missing_value": 2,
        "non_numeric": 1,
        "non_finite": 3,
    }
    assert d.first_skipped_lines == (3, 4, 5, 6, 8, 9, 11, 12)
    assert d.rows_total - d.rows_skipped == d.samples


def test_first_skipped_lines_capped_at_ten(tmp_path):
    text = "t,mx,my,mz\n" + "x,1,1,1\n" * 15 + "1,2,3,4\n"
    d = read_log(write(tmp_path, text))
    assert d.skipped_by_reason == {"non_numeric": 15}
    assert d.first_skipped_lines == tuple(range(2, 12))


def test_bad_accel_has_its_own_reason(tmp_path):
    text = (
        "t,mx,my,mz,ax,ay,az\n"
        "0,1,1,1,0,0,-9.8\n"
        "1,1,1,1,,0,-9.8\n"  # line 3: bad accel (missing)
        "2,1,1,1,0,nan,-9.8\n"  # line 4: bad accel (nan)
        "3,1,1,1,0,0,x\n"  # line 5: bad accel (text)
        "4,nan,1,1,0,0,nan\n"  # line 6: the field decides: non_finite
    )
    d = read_log(write(tmp_path, text))
    assert d.samples == 1
    assert d.skipped_by_reason == {"non_finite": 1, "bad_accel": 3}
    assert d.first_skipped_lines == (3, 4, 5, 6)


def test_non_monotonic_time_kept_in_order(tmp_path):
    text = "t,mx,my,mz\n0,1,1,1\n2,1,1,1\n1,1,1,1\n1,2,1,1\n3,1,1,1\n0.5,1,1,1\n"
    st = LogStats("")
    chunks = list(iter_log(write(tmp_path, text), st))
    np.testing.assert_array_equal(np.concatenate([c.t_s for c in chunks]), [0, 2, 1, 1, 3, 0.5])
    assert st.non_monotonic_t == 2
    assert st.first_non_monotonic_lines == [4, 7]  # reported, with where
    assert st.rows_skipped == 0


def test_duplicate_rows_are_refused_like_the_service(tmp_path):
    # the same time and field twice is a repeated record (the service: mag_duplicate);
    # the same time with another field is a second sample and is kept
    text = "t,mx,my,mz\n0,1,1,1\n1,1,1,1\n1,1,1,1\n1,2,1,1\n2,1,1,1\n"
    d = read_log(write(tmp_path, text))
    np.testing.assert_array_equal(d.t_s, [0, 1, 1, 2])
    assert d.skipped_by_reason == {"duplicate": 1}
    assert d.first_skipped_lines == (4,)


def test_unbalanced_quote_is_malformed(tmp_path):
    text = 't,mx,my,mz\n0,1,1,1\n1,"1,1,1\n2,1,1,1\n'
    d = read_log(write(tmp_path, text))
    assert d.samples == 2
    assert d.skipped_by_reason == {"malformed_csv": 1}


def test_unbalanced_quote_never_swallows_the_rows_after_it(tmp_path):
    # issue 16 item 7: a quote at row 1000 of 3001 used to hide 998 rows uncounted
    rows = [f"{i},{i % 7},{i % 5},{i % 3}" for i in range(3001)]
    rows[1000] = '1000,"4,0,1'
    d = read_log(write(tmp_path, "t,mx,my,mz\n" + "\n".join(rows) + "\n"))
    assert d.rows_total == 3001
    assert d.samples == 3000 and d.skipped_by_reason == {"malformed_csv": 1}
    assert d.first_skipped_lines == (1002,)
    assert d.samples + d.rows_skipped == d.rows_total  # every row used or counted


def test_quoted_fields_still_read(tmp_path):
    d = read_log(write(tmp_path, '"t","mx","my","mz"\n"0","1","2","3"\n1,4,5,6\n'))
    np.testing.assert_array_equal(d.raw, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize("text", ["1_00.5", "\u0661\u0662", "\u0661.5", "0x10", "1e", "--1",
                                  "\uff11", "1.5\u00a0"])
def test_python_only_number_syntax_is_refused(tmp_path, text):
    d = read_log(write(tmp_path, f"t,mx,my,mz\n0,1,2,3\n1,{text},2,3\n2,1,2,3\n"))
    assert d.samples == 2
    assert d.skipped_by_reason == {"non_numeric": 1}


def test_plain_numbers_of_every_spelling_are_read(tmp_path):
    d = read_log(write(tmp_path, "t,mx,my,mz\n0,+1.,-.5,2E-3\n1, 7 ,1e+2,-0\n"))
    np.testing.assert_array_equal(d.raw, [[1.0, -0.5, 0.002], [7.0, 100.0, 0.0]])


def test_a_giant_line_is_bounded_and_counted(tmp_path):
    from magsphere.csvlog import MAX_LINE_CHARS

    giant = "1," + "9" * (3 * MAX_LINE_CHARS) + ",1,1"
    d = read_log(write(tmp_path, f"t,mx,my,mz\n0,1,1,1\n{giant}\n2,1,1,1\n"))
    assert d.samples == 2
    assert d.skipped_by_reason == {"line_too_long": 1}
    assert d.first_skipped_lines == (3,)


def test_giant_line_memory_is_bounded(tmp_path):
    # issue 16: a single 200 MB line took 2.4 GB; now it is read in bounded pieces
    import subprocess
    import sys

    p = tmp_path / "giant.csv"
    with open(p, "w") as fh:
        fh.write("t,mx,my,mz\n0,1,1,1\n1,")
        block = "7" * (1 << 20)
        for _ in range(64):  # one 64 MB line
            fh.write(block)
        fh.write(",1,1\n2,1,1,1\n")
    # the child's own peak (VmHWM): ru_maxrss would carry the parent's across fork + exec
    code = ("import sys; from magsphere.csvlog import read_log; d = read_log(sys.argv[1]); "
            "hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM')][0]; "
            "print(d.samples, repr(d.skipped_by_reason).replace(' ', ''), hwm.split()[1])")
    out = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "2" and "line_too_long" in out[1]
    assert int(out[-1]) < 200 * 1024  # kB: far below the 64 MB line (interpreter + numpy)


def test_large_file_in_chunks(tmp_path):
    n = 40000  # more than one internal chunk
    t = np.arange(n) * 0.01
    rows = "\n".join(f"{ti:.2f},{i},{-i},{2 * i},0,0,-9.81" for i, ti in enumerate(t))
    d = read_log(write(tmp_path, "t_s,mx,my,mz,ax,ay,az\n" + rows + "\n"))
    assert d.samples == n
    np.testing.assert_allclose(d.t_s, t, atol=1e-9)
    np.testing.assert_array_equal(d.raw[-1], [n - 1, -(n - 1), 2 * (n - 1)])
    assert d.non_monotonic_t == 0


@pytest.mark.parametrize(
    "header,match",
    [
        ("t,mx,mz", r"missing magnetometer column 'my'; columns found: 't', 'mx', 'mz'"),
        ("t,x,y,z", r"missing magnetometer columns 'mx', 'my', 'mz'"),
        ("time,mx,my,mz", r"missing time column 't' \(or 't_s'.*columns found: 'time'"),
        ("t,mx,my,mz,ax", r"accelerometer columns are incomplete: found ax, missing ay, az"),
        ("t,mx,my,mz,ax,az", r"found ax, az, missing ay"),
        ("t,mx,my,mx,mz", r"'mx' appears more than once"),
    ],
)
def test_header_errors_name_the_column(tmp_path, header, match):
    with pytest.raises(LogFormatError, match=match):
        read_log(write(tmp_path, header + "\n1,2,3,4,5,6\n"))


@pytest.mark.parametrize("sep", [";", "\t", "|"])
def test_delimiter_is_sniffed(tmp_path, sep):
    text = sep.join(["t_s", "mx", "my", "mz"]) + "\n" + sep.join(["0", "1", "2", "3"]) + "\n"
    d = read_log(write(tmp_path, text))
    np.testing.assert_array_equal(d.raw, [[1, 2, 3]])


def test_whitespace_separated_is_reported(tmp_path):
    with pytest.raises(LogFormatError, match="whitespace-separated"):
        read_log(write(tmp_path, "t_s mx my mz\n0 1 2 3\n"))


def test_decimal_comma_semicolon_file(tmp_path):
    text = "t_s;mx;my;mz\n0,0;1,5;2,5;3,5\n"
    with pytest.raises(LogFormatError, match="decimal comma"):
        read_log(write(tmp_path, text))


def test_columns_map_other_names_and_gyro(tmp_path):
    text = ("time;mag_x;mag_y;mag_z;acc_x;acc_y;acc_z;wx;wy;wz\n"
            "0.5;1;2;3;0;0;-9.8;0.1;0.2;0.3\n")
    cols = parse_columns("t=time,mx=mag_x,my=mag_y,mz=mag_z,ax=acc_x,ay=acc_y,az=acc_z,"
                         "gx=wx,gy=wy,gz=wz")
    st = LogStats("")
    (chunk,) = list(iter_log(write(tmp_path, text), st, columns=cols))
    np.testing.assert_array_equal(chunk.t_s, [0.5])
    np.testing.assert_array_equal(chunk.raw, [[1, 2, 3]])
    np.testing.assert_array_equal(chunk.accel, [[0, 0, -9.8]])
    np.testing.assert_array_equal(chunk.gyro, [[0.1, 0.2, 0.3]])
    assert st.has_gyro and st.has_accel


def test_gyro_columns_by_default_name(tmp_path):
    (chunk,) = list(iter_log(write(tmp_path, "t,mx,my,mz,gx,gy,gz\n0,1,2,3,4,5,6\n")))
    assert chunk.accel is None
    np.testing.assert_array_equal(chunk.gyro, [[4, 5, 6]])
    with pytest.raises(LogFormatError, match="gyro columns are incomplete"):
        read_log(write(tmp_path, "t,mx,my,mz,gx\n0,1,2,3,4\n"))


@pytest.mark.parametrize("spec,match", [("t", "not ROLE=NAME"), ("q=x", "unknown role"),
                                        ("t=a,t=b", "given twice")])
def test_bad_columns_spec(spec, match):
    with pytest.raises(LogFormatError, match=match):
        parse_columns(spec)


def test_mapped_column_missing_names_the_flag(tmp_path):
    with pytest.raises(LogFormatError, match="missing magnetometer column 'mag_y'.*--columns"):
        read_log(write(tmp_path, "time,mag_x,mz\n0,1,2\n"),
                 columns=parse_columns("t=time,mx=mag_x,my=mag_y"))


@pytest.mark.parametrize(
    "text,match",
    [
        ("", "empty file"),
        ("\n\n  \n", "empty file"),
        ("t,mx,my,mz\n", "no data rows"),
        ("t,mx,my,mz\n\n\n", "no data rows"),
        ("0.0,1,2,3\n0.1,1,2,3\n", "no header row: line 1 looks like data"),
        ("t,mx,my,mz\nnan,1,1,1\n1,2\n", r"no usable rows: all 2 data rows were skipped"),
    ],
)
def test_empty_header_only_no_header_no_usable(tmp_path, text, match):
    with pytest.raises(LogFormatError, match=match):
        read_log(write(tmp_path, text))


def test_missing_unreadable_and_binary_files(tmp_path):
    with pytest.raises(LogFormatError, match="log file not found"):
        read_log(tmp_path / "nope.csv")
    with pytest.raises(LogFormatError, match="is a directory"):
        read_log(tmp_path)
    p = tmp_path / "bin.csv"
    p.write_bytes(b"t,mx,my,mz\n\xff\xfe\x00\x81\n")
    with pytest.raises(LogFormatError, match="not UTF-8"):
        read_log(p)
    assert issubclass(LogFormatError, ValueError)


SHARED_FILES = [
    ("ck_explorer_accmag/mag.csv", 12000, True),
    ("qmc5883l_tomisuarez/mag_filtered.csv", 22745, False),
    ("ximu_fusion_example/mag.csv", 13514, True),
    ("iphone_simorxb/mag_uncal.csv", 2810, True),
]


@pytest.mark.parametrize("rel,count,has_accel", SHARED_FILES)
def test_shared_recordings(rel, count, has_accel):
    path = SHARED / rel
    if not path.is_file():
        pytest.skip(f"shared data not present: {path}")
    d = read_log(path)
    assert d.samples == count
    assert d.rows_total == count and d.rows_skipped == 0
    assert (d.accel is not None) == has_accel
    assert np.all(np.isfinite(d.raw))
