"""Tests of magsphere/geomag.py.

The reference rows are NOAA/NCEI's official WMM2025 test values (the table
published with the model: date, height above the WGS 84 ellipsoid, geodetic
latitude and longitude, then F, inclination and declination), printed there to
0.1 nT and 0.01 deg.
"""

from __future__ import annotations

import datetime

import pytest

from magsphere.geomag import GeoField, _decimal_year, field_at, model_life_span

# (decimal year, height km, lat deg, lon deg, F nT, I deg, D deg)
WMM2025_TEST_VALUES = [
    (2025.0, 0.0, 80.0, 0.0, 55178.5, 83.21, 1.28),
    (2025.0, 0.0, 0.0, 120.0, 41064.3, -14.93, -0.16),
    (2025.0, 0.0, -80.0, 240.0, 54698.2, -72.00, 68.78),
    (2025.0, 100.0, 80.0, 0.0, 52964.9, 83.26, 0.85),
    (2025.0, 100.0, 0.0, 120.0, 39032.1, -15.08, -0.15),
    (2025.0, 100.0, -80.0, 240.0, 52035.0, -72.19, 68.21),
    (2027.5, 0.0, 80.0, 0.0, 55253.9, 83.24, 2.59),
    (2027.5, 0.0, 0.0, 120.0, 41036.9, -14.65, -0.24),
    (2027.5, 0.0, -80.0, 240.0, 54474.2, -71.92, 68.49),
    (2027.5, 100.0, 80.0, 0.0, 53034.3, 83.29, 2.16),
    (2027.5, 100.0, 0.0, 120.0, 39007.4, -14.81, -0.23),
    (2027.5, 100.0, -80.0, 240.0, 51825.7, -72.10, 67.93),
]

DATES = {2025.0: datetime.date(2025, 1, 1), 2027.5: datetime.datetime(2027, 7, 2, 12, 0)}


def test_decimal_year():
    assert _decimal_year(datetime.date(2025, 1, 1)) == 2025.0
    assert _decimal_year(datetime.datetime(2027, 7, 2, 12, 0)) == pytest.approx(2027.5, abs=1e-12)
    plus2 = datetime.timezone(datetime.timedelta(hours=2))
    aware = datetime.datetime(2027, 7, 2, 14, 0, tzinfo=plus2)
    assert _decimal_year(aware) == pytest.approx(2027.5, abs=1e-12)


@pytest.mark.parametrize("year,h_km,lat,lon,f_nt,inc,dec", WMM2025_TEST_VALUES)
def test_official_wmm2025_test_values(year, h_km, lat, lon, f_nt, inc, dec):
    g = field_at(lat, lon, h_km * 1000.0, DATES[year])
    assert isinstance(g, GeoField)
    assert g.declination_deg == pytest.approx(dec, abs=0.0051)
    assert g.inclination_deg == pytest.approx(inc, abs=0.0051)
    assert g.intensity_ut == pytest.approx(f_nt / 1000.0, abs=0.051e-3)
    assert g.model == "WMM-2025"
    assert 0.0 < g.horizontal_ut < g.intensity_ut


def test_longitude_east_west_equivalent():
    when = datetime.date(2026, 12, 15)
    assert field_at(-80.0, 240.0, 0.0, when) == field_at(-80.0, -120.0, 0.0, when)


def test_life_span_covers_2026_12():
    first, end, name = model_life_span()
    assert (first, end, name) == (2025.0, 2030.0, "WMM-2025")
    g = field_at(48.1, 11.6, 520.0, datetime.date(2026, 12, 1))  # Munich
    assert 3.0 < g.declination_deg < 6.0
    assert 63.0 < g.inclination_deg < 66.0
    assert 47.0 < g.intensity_ut < 50.0
    assert g.caution is None


def test_cross_check_with_pygeomag():
    """An independent port of NOAA's legacy C code (pygeomag) agrees within 0.1 deg."""
    pygeomag = pytest.importorskip("pygeomag")
    ref = pygeomag.GeoMag()  # its default coefficients are WMM-2025
    when = datetime.date(2026, 12, 15)
    for lat, lon, alt_m in [(48.1, 11.6, 520.0), (-33.9, 151.2, 0.0), (64.1, -21.9, 30.0),
                            (37.8, -122.4, 10.0), (-54.8, -68.3, 0.0), (1.3, 103.8, 15.0)]:
        g = field_at(lat, lon, alt_m, when)
        r = ref.calculate(glat=lat, glon=lon, alt=alt_m / 1000.0, time=_decimal_year(when))
        assert abs(g.declination_deg - r.d) < 0.1
        assert abs(g.inclination_deg - r.i) < 0.1
        assert abs(g.intensity_ut - r.f / 1000.0) < 0.05


def test_caution_near_magnetic_pole():
    g = field_at(86.0, 150.0, 0.0, datetime.date(2026, 12, 15))
    assert g.horizontal_ut < 2.0
    assert g.caution is not None and g.caution.startswith("blackout zone")


@pytest.mark.parametrize(
    "args,match",
    [
        ((0.0, 0.0, 0.0, datetime.date(2024, 12, 31)), "outside the life span"),
        ((0.0, 0.0, 0.0, datetime.date(2030, 1, 1)), "outside the life span"),
        ((91.0, 0.0, 0.0, datetime.date(2026, 12, 1)), "latitude"),
        ((0.0, -181.0, 0.0, datetime.date(2026, 12, 1)), "longitude"),
        ((0.0, 361.0, 0.0, datetime.date(2026, 12, 1)), "longitude"),
        ((float("nan"), 0.0, 0.0, datetime.date(2026, 12, 1)), "lat_deg must be a finite"),
        ((0.0, 0.0, float("inf"), datetime.date(2026, 12, 1)), "alt_m must be a finite"),
        ((0.0, 0.0, -5000.0, datetime.date(2026, 12, 1)), "altitude"),
        ((0.0, 0.0, 1.0e7, datetime.date(2026, 12, 1)), "altitude"),
        ((0.0, 0.0, 0.0, "2026-12-01"), "datetime.date"),
    ],
)
def test_bad_input_raises(args, match):
    with pytest.raises(ValueError, match=match):
        field_at(*args)
