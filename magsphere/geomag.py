"""Earth's main field from the World Magnetic Model (declination for true heading).

Uses NOAA's ``wmm-calculator`` package (module ``wmm``, built on ``geomaglib``),
which ships the WMM2025 coefficients (epoch 2025.0, valid 2025.0 to 2030.0).

The model's 5-year life span is enforced: a date outside it raises GeomagError
(reason ``outside_life_span``) rather than returning an extrapolation; the service
then publishes no true heading and says why, but never stops (magnetic heading
needs no model). Positions are geodetic (WGS 84); the
altitude is the height above the WGS 84 ellipsoid in metres (not above mean sea
level; the two differ by the geoid height, up to about 100 m, which changes the
declination by far less than the model's own uncertainty).
"""

from __future__ import annotations

import calendar
import datetime
import enum
import functools
import math
import warnings
from dataclasses import dataclass

__all__ = [
    "ALT_MAX_M",
    "ALT_MIN_M",
    "BLACKOUT_H_UT",
    "CAUTION_H_UT",
    "GeoField",
    "GeomagError",
    "GeomagReason",
    "field_at",
    "model_life_span",
]

#: Altitude range (m above the WGS 84 ellipsoid) where the WMM meets its specification.
ALT_MIN_M = -1_000.0
ALT_MAX_M = 850_000.0
#: Horizontal intensity (uT) below which the WMM military specification declares the
#: blackout zone (2000 nT) and the caution zone (6000 nT) around the magnetic poles.
BLACKOUT_H_UT = 2.0
CAUTION_H_UT = 6.0


class GeomagReason(enum.StrEnum):
    """Why the model gave no field (the reason a true heading is absent)."""

    BAD_INPUT = "bad_input"                  # a coordinate not finite or out of range
    OUTSIDE_LIFE_SPAN = "outside_life_span"  # the date is outside the model's validity


class GeomagError(ValueError):
    """The World Magnetic Model cannot answer; ``reason`` is a :class:`GeomagReason`."""

    def __init__(self, reason: GeomagReason, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class GeoField:
    """The geomagnetic main field at one place and date (World Magnetic Model).

    declination_deg: angle from true north to magnetic north, east positive (deg).
    inclination_deg: dip below the horizontal, positive downwards (deg).
    intensity_ut: total intensity F (uT).
    horizontal_ut: horizontal intensity H (uT); compasses degrade as it shrinks.
    model: the model name from the coefficient file, e.g. "WMM-2025".
    caution: None, or a note when H < 6 uT (caution zone) or H < 2 uT (blackout
        zone near a magnetic pole, where declination is unreliable).
    """

    declination_deg: float
    inclination_deg: float
    intensity_ut: float
    horizontal_ut: float = math.nan
    model: str = ""
    caution: str | None = None


@functools.lru_cache(maxsize=1)
def _coefficients() -> dict:
    """The WMM coefficient set shipped with ``wmm-calculator`` (parsed once)."""
    from wmm import wmm_calc

    return wmm_calc().load_coeffs()


def model_life_span() -> tuple[float, float, str]:
    """(first, end) decimal years of the model's validity, end excluded, and its name."""
    coefs = _coefficients()
    epoch = float(coefs["epoch"])
    return epoch, epoch + 5.0, str(coefs["model_name"])


def _decimal_year(when: datetime.date) -> float:
    """Decimal year as the WMM software computes it; a datetime's time of day counts."""
    if isinstance(when, datetime.datetime):
        if when.tzinfo is not None:
            when = when.astimezone(datetime.UTC).replace(tzinfo=None)
        seconds = when.hour * 3600 + when.minute * 60 + when.second + when.microsecond * 1e-6
    elif isinstance(when, datetime.date):
        seconds = 0.0
    else:
        raise ValueError(f"when must be a datetime.date, got {type(when).__name__}")
    days_in_year = 366 if calendar.isleap(when.year) else 365
    day = when.timetuple().tm_yday - 1 + seconds / 86400.0
    return when.year + day / days_in_year


def field_at(lat_deg: float, lon_deg: float, alt_m: float, when: datetime.date) -> GeoField:
    """Declination, inclination and intensity of the main field (World Magnetic Model).

    Parameters
    ----------
    lat_deg : float
        Geodetic latitude in degrees, -90 to 90 (north positive).
    lon_deg : float
        Longitude in degrees, -180 to 360 (east positive; 180 to 360 means west).
    alt_m : float
        Height above the WGS 84 ellipsoid in metres, ``ALT_MIN_M`` to ``ALT_MAX_M``.
    when : datetime.date
        The date; a ``datetime.datetime`` also gives the time of day (UTC when it
        carries a time zone, else taken as UTC).

    Returns
    -------
    GeoField

    Raises
    ------
    GeomagError (a ValueError)
        A coordinate that is not finite or out of range (``bad_input``), or a date
        outside the model's life span (``outside_life_span``; WMM2025: 2025-01-01
        to 2029-12-31).
    """
    for name, value in (("lat_deg", lat_deg), ("lon_deg", lon_deg), ("alt_m", alt_m)):
        try:
            ok = math.isfinite(float(value))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise GeomagError(GeomagReason.BAD_INPUT,
                              f"{name} must be a finite number, got {value!r}")
    lat, lon, alt = float(lat_deg), float(lon_deg), float(alt_m)
    if not -90.0 <= lat <= 90.0:
        raise GeomagError(GeomagReason.BAD_INPUT, f"latitude {lat} deg is outside -90 to 90")
    if not -180.0 <= lon <= 360.0:
        raise GeomagError(GeomagReason.BAD_INPUT,
                          f"longitude {lon} deg is outside -180 to 360")
    if not ALT_MIN_M <= alt <= ALT_MAX_M:
        raise GeomagError(
            GeomagReason.BAD_INPUT,
            f"altitude {alt} m is outside the World Magnetic Model's range "
            f"{ALT_MIN_M:g} to {ALT_MAX_M:g} m above the WGS 84 ellipsoid"
        )
    year = _decimal_year(when)
    first, end, name = model_life_span()
    if not first <= year < end:
        raise GeomagError(
            GeomagReason.OUTSIDE_LIFE_SPAN,
            f"date {when.isoformat()} is outside the life span of {name} "
            f"({first:g} to {end:g}, end excluded); a newer wmm-calculator is needed"
        )
    if lon > 180.0:
        lon -= 360.0
    return _field(lat, lon, alt, year)


@functools.lru_cache(maxsize=256)
def _field(lat: float, lon: float, alt_m: float, year: float) -> GeoField:
    """The WMM evaluation behind :func:`field_at` (validated inputs, cached)."""
    from wmm import wmm_calc

    calc = wmm_calc()
    with warnings.catch_warnings():
        # the package warns (with terminal colour codes) near the magnetic poles;
        # that information is returned in ``caution`` instead
        warnings.simplefilter("ignore")
        calc.setup_time(dyear=year)
        calc.setup_env(lat, lon, alt_m / 1000.0, unit="km", msl=False)
        out = calc.get_all()
    h_ut = float(out["h"][0]) / 1000.0
    caution = None
    if h_ut < BLACKOUT_H_UT:
        caution = (
            f"blackout zone: horizontal intensity {h_ut:.2f} uT < {BLACKOUT_H_UT:g} uT; "
            "declination and compass heading are unreliable here"
        )
    elif h_ut < CAUTION_H_UT:
        caution = (
            f"caution zone: horizontal intensity {h_ut:.2f} uT < {CAUTION_H_UT:g} uT; "
            "compass heading accuracy may be degraded here"
        )
    return GeoField(
        declination_deg=float(out["dec"][0]),
        inclination_deg=float(out["inc"][0]),
        intensity_ut=float(out["f"][0]) / 1000.0,
        horizontal_ut=h_ut,
        model=model_life_span()[2],
        caution=caution,
    )
