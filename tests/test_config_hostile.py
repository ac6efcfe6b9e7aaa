"""Hostile settings files are refused with ConfigError, never another exception
(found by benchmarks.fuzz, issue 16 item 7)."""

from __future__ import annotations

import pytest
from magsphere.online.config import ConfigError

from magsphere.service_config import load_service_config
from magsphere.settings import load_estimator_config

CASES = {
    "not UTF-8": b'[service]\nvehicle = "\xff\xfe"\n',
    "deep nesting": b"[service]\nvehicle = " + b"[" * 5000 + b"]" * 5000 + b"\n",
    "400-digit float setting": b"[service]\nfield_strength = " + b"9" * 400 + b"\n",
    "400-digit estimator float": b"[estimator]\nmax_fit_error = " + b"9" * 400 + b"\n",
    "5000-digit integer": b"[service]\nqueue_size = " + b"9" * 5000 + b"\n",
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_hostile_settings_file_is_a_config_error(tmp_path, name):
    f = tmp_path / "s.toml"
    f.write_bytes(CASES[name])
    with pytest.raises(ConfigError, match=str(f)):
        load_service_config(str(f))


@pytest.mark.parametrize("name", ["not UTF-8", "deep nesting", "400-digit estimator float",
                                  "5000-digit integer"])
def test_hostile_estimator_file_is_a_config_error(tmp_path, name):
    f = tmp_path / "e.toml"
    f.write_bytes(CASES[name].replace(b"[service]", b"[estimator]"))
    with pytest.raises(ConfigError):
        load_estimator_config(str(f))
