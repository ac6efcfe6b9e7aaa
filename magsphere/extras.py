"""The optional parts of magsphere and the pip extra that installs each.

The base install (numpy, scipy, filterpy) runs the estimator, ``fit``, ``replay``
and ``export`` on CSV logs. Everything else is an extra named in pyproject's
``[project.optional-dependencies]``; a command that needs one it lacks stops with
ONE line naming it (:class:`MissingExtra`), never a traceback.
"""

from __future__ import annotations

import importlib

#: Modules each extra provides (import names; pyproject lists the distributions).
#: The service needs orjson (wire formats) and wmm (declination) whichever
#: transport it runs, so both transport extras carry them.
EXTRA_MODULES: dict[str, tuple[str, ...]] = {
    "zenoh": ("zenoh", "orjson", "wmm"),
    "can": ("can", "cantools", "orjson", "wmm"),
    "viz": ("rerun", "matplotlib"),
    "logs": ("pymavlink", "pyulog", "rosbags"),
    "ros2": ("zenoh", "orjson", "wmm", "rosbags", "xxhash"),
}


class MissingExtra(ImportError):
    """A command needs an extra that is not installed (the message is one line)."""

    def __init__(self, command: str, extra: str, module: str) -> None:
        super().__init__(
            f"{command} needs the {extra!r} extra: pip install 'magsphere[{extra}]'"
        )
        self.command = command
        self.extra = extra
        self.module_name = module


def extra_for(module: str | None) -> str | None:
    """The extra providing ``module`` (a dotted name is read by its top level)."""
    if not module:
        return None
    top = module.split(".", 1)[0]
    return next((extra for extra, mods in EXTRA_MODULES.items() if top in mods), None)


def require(command: str, extra: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise MissingExtra unless every module of ``extra`` (or just ``modules``) imports."""
    for module in EXTRA_MODULES[extra] if modules is None else modules:
        try:
            importlib.import_module(module)
        except ImportError:
            raise MissingExtra(command, extra, module) from None


__all__ = ["EXTRA_MODULES", "MissingExtra", "extra_for", "require"]
