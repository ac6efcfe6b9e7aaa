"""The export files' text: ArduPilot ``.parm``, QGroundControl ``.params``, ROS 2 YAML.

Numbers are written positionally with the shortest digits that read back to the
same double, always with a decimal point (no exponent: every loader we target
parses that; the point keeps YAML from reading 1.0 as an integer, which a ROS 2
double array refuses). The maths is in
:mod:`magsphere.exports`; this module only lays the values out.
"""

from __future__ import annotations

import json

import numpy as np

from magsphere.exports import ParameterSet, RosCalibration

#: QGroundControl's parameter type for a float (MAV_PARAM_TYPE_REAL32).
_QGC_REAL32 = 9


def number(value: float) -> str:
    """Shortest positional decimal that reads back to ``value`` (``1.0``, not ``1``)."""
    return np.format_float_positional(float(value), unique=True, trim="0")


def _comments(header: list[str], notes: tuple[str, ...]) -> list[str]:
    return [f"# {h}" for h in header] + [f"# NOTE: {n}" for n in notes]


def ardupilot_parm(params: ParameterSet, header: list[str]) -> str:
    """Mission Planner / MAVProxy ``.parm``: ``NAME,value`` lines, ``#`` comments."""
    lines = _comments(header, params.notes)
    lines += [f"{name},{number(value)}" for name, value in params.values]
    return "\n".join(lines) + "\n"


def qgc_params(params: ParameterSet, header: list[str], system_id: int = 1,
               component_id: int = 1) -> str:
    """QGroundControl ``.params``: tab-separated ``sys comp NAME value type`` lines."""
    lines = _comments(header, params.notes)
    lines += ["#", "# Vehicle-Id Component-Id Name Value Type"]
    lines += [f"{system_id}\t{component_id}\t{name}\t{number(value)}\t{_QGC_REAL32}"
              for name, value in params.values]
    return "\n".join(lines) + "\n"


def _list(values) -> str:
    return "[" + ", ".join(number(v) for v in values) + "]"


def ros_yaml(cal: RosCalibration, header: list[str], notes: tuple[str, ...] = (),
             node: str = "/**", extra: dict[str, str] | None = None) -> str:
    """ROS 2 parameter file: ``node: ros__parameters: calibration: ...``.

    ``/**`` (the default node) applies the parameters to whichever node loads the
    file; ``node`` is written as given (a ROS node name needs no quoting). Strings
    are written as JSON strings, which YAML reads unchanged.
    """
    lines = _comments(header, notes)
    lines += [f"{node}:", "  ros__parameters:", "    calibration:"]
    ind = "      "
    lines.append(f"{ind}offset: {_list(cal.offset_t)}")
    lines.append(f"{ind}matrix: {_list(cal.matrix)}")
    if cal.alignment is not None:
        lines.append(f"{ind}alignment: {_list(cal.alignment)}")
    lines.append(f"{ind}field_strength: {number(cal.field_strength_t)}")
    lines.append(f'{ind}units: "T"')
    lines.append(f'{ind}frame: "FLU"')
    for key, value in (extra or {}).items():
        lines.append(f"{ind}{key}: {json.dumps(value)}")
    return "\n".join(lines) + "\n"


__all__ = ["ardupilot_parm", "number", "qgc_params", "ros_yaml"]
