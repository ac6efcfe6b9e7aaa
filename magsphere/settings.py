"""Loading settings files (TOML) into the estimator's configuration.

A settings file may hold several tables (the service adds its own later); this
module reads only the ``[estimator]`` table, whose keys are the field names of
:class:`online.config.EstimatorConfig`. A missing table means all defaults.

Every problem is reported as :class:`online.config.ConfigError` with a message
that names the file and the key: an unreadable file, a TOML syntax error, an
``estimator`` entry that is not a table, an unknown key (with the closest known
name when there is one), or a value of the wrong type or out of range.
"""

from __future__ import annotations

import difflib
import os
import tomllib
from dataclasses import fields
from typing import Any

from magsphere.online.config import ConfigError, EstimatorConfig

__all__ = [
    "ESTIMATOR_TABLE", "estimator_config_from_table", "load_estimator_config", "unknown_key",
]

#: Name of the TOML table holding the estimator settings.
ESTIMATOR_TABLE = "estimator"


def unknown_key(where: str, key: str, known, what: str = "key") -> ConfigError:
    """The error for an unknown key (or table), with the closest known name as a hint."""
    close = difflib.get_close_matches(key, list(known), n=1)
    if what == "table":
        hint = f" (did you mean [{close[0]}]?)" if close else ""
        return ConfigError(f"{where}: unknown table [{key}]{hint}")
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return ConfigError(f"{where}: unknown {what} {key!r}{hint}")


def _field_types() -> dict[str, str]:
    """EstimatorConfig field name -> its annotation as written ("float" or "int")."""
    return {f.name: str(f.type) for f in fields(EstimatorConfig)}


def estimator_config_from_table(table: Any, where: str = ESTIMATOR_TABLE) -> EstimatorConfig:
    """EstimatorConfig from a parsed ``[estimator]`` table (a dict).

    Parameters
    ----------
    table : dict
        Keys are EstimatorConfig field names; values are numbers. Integers are
        accepted for float fields; floats are not accepted for integer fields.
    where : str
        Prefix for error messages (e.g. ``"cfg.toml: [estimator]"``).

    Raises
    ------
    ConfigError
        ``table`` is not a table, a key is unknown, or a value is unusable; the
        message names the key.
    """
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: must be a table of settings, got {type(table).__name__}")
    types = _field_types()
    values: dict[str, Any] = {}
    for key, value in table.items():
        if key not in types:
            raise unknown_key(where, key, types)
        if types[key] == "float" and isinstance(value, int) and not isinstance(value, bool):
            try:
                value = float(value)
            except OverflowError:  # a 400-digit integer (found by benchmarks.fuzz)
                raise ConfigError(f"{where}: {key}: number out of range") from None
        values[key] = value
    try:
        return EstimatorConfig(**values)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_estimator_config(path: str | os.PathLike[str]) -> EstimatorConfig:
    """Read the ``[estimator]`` table of a TOML file into an EstimatorConfig.

    Parameters
    ----------
    path : str or path-like
        The TOML file. Other tables in it are ignored (they belong to other parts).

    Returns
    -------
    EstimatorConfig
        Defaults for every key the table does not set (all defaults without it).

    Raises
    ------
    ConfigError
        The file cannot be read or parsed, or the table is not usable (see
        :func:`estimator_config_from_table`).
    """
    src = os.fspath(path)
    try:
        with open(src, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{src}: settings file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{src}: is a directory, not a settings file") from None
    except OSError as exc:
        raise ConfigError(f"{src}: cannot read settings file: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{src}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{src}: not UTF-8 text ({exc.reason})") from None
    except RecursionError:  # tomllib recurses per nested array (benchmarks.fuzz)
        raise ConfigError(f"{src}: not valid TOML: nested too deeply") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits (benchmarks.fuzz)
        raise ConfigError(f"{src}: not valid TOML: {exc}") from None
    if ESTIMATOR_TABLE not in doc:
        return EstimatorConfig()
    return estimator_config_from_table(doc[ESTIMATOR_TABLE], f"{src}: [{ESTIMATOR_TABLE}]")
