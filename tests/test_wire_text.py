"""A lone surrogate in a string cannot silence the heading stream (issue 16, item 2).

A unit label that is not Unicode text (a lone surrogate, e.g. from a non-UTF-8
command line through surrogateescape) is written as its visible escape by every
heading encoder, and refused by the heading decoder.
"""

from __future__ import annotations

import orjson
import pytest
from magsphere.online.types import HeadingOutput
from magsphere.transport import wire

BAD_UNITS = ["\ud800", "u\udcffT", "\udfff\ud800"]


def _out(units: str) -> HeadingOutput:
    return HeadingOutput(1.5, 7, 12.5, None, 0.8, "accepted", (1.0, 2.0, 3.0), units, False)


@pytest.mark.parametrize("units", BAD_UNITS)
def test_heading_encoders_never_fail_on_a_lone_surrogate(units):
    for enc in (wire.heading_to_json, wire.compensated_to_json):
        obj = orjson.loads(enc(_out(units)))  # strict UTF-8 JSON
        assert obj["seq"] == 7 and obj["field"] == [1.0, 2.0, 3.0]
        assert obj["units"] == units.encode("utf-8", "backslashreplace").decode()
    back = wire.heading_from_json(wire.heading_to_json(_out(units)))
    assert back.heading_deg == 12.5 and "\\u" in back.units
    frame = wire.encode_heading(_out(units))
    assert wire.decode_heading(frame).heading_deg == pytest.approx(12.5)


def test_plain_units_are_written_as_they_are():
    assert orjson.loads(wire.heading_to_json(_out("µT")))["units"] == "µT"


def test_heading_decoder_refuses_a_lone_surrogate():
    text = ('{"t": 1.0, "seq": 1, "heading_deg": 1.0, "true_heading_deg": null, '
            '"uncertainty_deg": null, "state": "accepted", "field": null, '
            '"units": "\\ud800"}')
    with pytest.raises(wire.WireError, match="surrogate"):
        wire.heading_from_json(text.encode())
