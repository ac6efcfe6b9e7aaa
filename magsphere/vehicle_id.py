"""Vehicle ids: the rule an id must follow, and its state file name.

An id reaches a file name (the persisted record), Zenoh key expressions and log
lines, so it is checked before any of them. The rule (docs/service.md):

- 1 to ``MAX_CHARS`` (64) characters;
- ASCII letters and digits, and ``- _ . : ~ @ +``;
- the first character a letter or a digit (no hidden files, no ``.``/``..``).

``"*"`` is not an id: in the configuration it means "every vehicle" (fleet mode).

The state file name is an injective encoding of the id (percent-encoding of every
byte of its UTF-8 form outside ``A-Z a-z 0-9 - _ . ~``, RFC 3986's unreserved set),
so two vehicles never share a file, whatever the ids. Ids of those characters map
to the same file as before the encoding was introduced (``car-1.calibration.json``).
"""

from __future__ import annotations

import re
import urllib.parse

#: Longest vehicle id accepted (characters).
MAX_CHARS = 64
#: Suffix of a vehicle's state file in the state folder.
STATE_SUFFIX = ".calibration.json"

_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:~@+-]*")


def problem(vehicle: object) -> str | None:
    """Why ``vehicle`` is not a usable id (a sentence), or None when it is one."""
    if not isinstance(vehicle, str):
        return f"a vehicle id must be a string, got {type(vehicle).__name__}"
    if not vehicle:
        return "a vehicle id must not be empty"
    if len(vehicle) > MAX_CHARS:
        return f"a vehicle id has at most {MAX_CHARS} characters, got {len(vehicle)}"
    if _ID.fullmatch(vehicle) is None:
        return ("a vehicle id starts with a letter or digit and holds only ASCII letters, "
                "digits and - _ . : ~ @ +")
    return None


def is_valid(vehicle: object) -> bool:
    """True when ``vehicle`` follows the rule (see :func:`problem`)."""
    return isinstance(vehicle, str) and len(vehicle) <= MAX_CHARS and \
        _ID.fullmatch(vehicle) is not None


def shown(vehicle: object, limit: int = 80) -> str:
    """A refused id as it may appear in a log line: ASCII escapes, bounded length."""
    text = ascii(vehicle)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def state_file_name(vehicle: str) -> str:
    """The file name (no folder) of ``vehicle``'s persisted record; injective in the id."""
    return urllib.parse.quote(vehicle, safe="", errors="surrogatepass") + STATE_SUFFIX
