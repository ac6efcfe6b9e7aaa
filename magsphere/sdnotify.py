"""systemd's notify protocol (sd_notify) with the standard library only.

With ``Type=notify`` and ``WatchdogSec=`` in the unit, systemd passes
``NOTIFY_SOCKET`` (a datagram socket: a path, or ``@name`` for the abstract
namespace) and ``WATCHDOG_USEC`` (and ``WATCHDOG_PID``) to the service. The
service sends ``READY=1`` once it serves, ``WATCHDOG=1`` at least every
``WATCHDOG_USEC`` (here at half of it, from its processing loop, so a stuck loop
stops feeding it and systemd restarts the service) and ``STOPPING=1`` when it
begins to stop. Outside systemd (no ``NOTIFY_SOCKET``) every call does nothing.
A failing send is logged once and never raised: notification must not stop the
service.
"""

from __future__ import annotations

import logging
import os
import socket
import time

log = logging.getLogger(__name__)

#: Fraction of WATCHDOG_USEC between two WATCHDOG=1 messages (systemd's advice: half).
WATCHDOG_FRACTION = 0.5


class Notifier:
    """Sends READY/WATCHDOG/STOPPING/STATUS to systemd when it asked for them."""

    def __init__(self, environ: dict[str, str] | None = None, now=time.monotonic) -> None:
        env = os.environ if environ is None else environ
        self._now = now
        self._address = _address(env.get("NOTIFY_SOCKET", ""))
        self.watchdog_interval_s = _watchdog_interval(env)
        self._next_ping = -float("inf")
        self._sock: socket.socket | None = None
        self._failed = False
        self._stopping = False

    @property
    def enabled(self) -> bool:
        """True when systemd gave a notification socket."""
        return self._address is not None

    def send(self, message: str) -> bool:
        """Send one notification (``KEY=VALUE`` lines); False when not sent."""
        if self._address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(message.encode("utf-8", "replace"), self._address)
        except OSError as exc:
            if not self._failed:
                log.warning("systemd notification %r failed: %s", message.split("\n")[0], exc)
                self._failed = True
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        """The service is up and serving (``READY=1``)."""
        self._next_ping = self._now() + self._period()
        return self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def stopping(self) -> bool:
        """The service begins to stop (``STOPPING=1``, sent once)."""
        if self._stopping:
            return False
        self._stopping = True
        self.watchdog_interval_s = None  # systemd now waits TimeoutStopSec instead
        return self.send("STOPPING=1")

    def watchdog_if_due(self) -> None:
        """``WATCHDOG=1`` when half of WATCHDOG_USEC passed since the last one (cheap)."""
        if self.watchdog_interval_s is None:
            return
        now = self._now()
        if now >= self._next_ping:
            self._next_ping = now + self._period()
            self.send("WATCHDOG=1")

    def _period(self) -> float:
        w = self.watchdog_interval_s
        return float("inf") if w is None else WATCHDOG_FRACTION * w

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _address(value: str) -> str | bytes | None:
    if not value:
        return None
    if value.startswith("@"):  # abstract namespace: a leading NUL byte
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    log.warning("NOTIFY_SOCKET=%r is neither a path nor @abstract: not used", value)
    return None


def _watchdog_interval(env) -> float | None:
    """WATCHDOG_USEC in seconds, None when unset, invalid or meant for another process."""
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if not usec:
        return None
    if pid and pid != str(os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("WATCHDOG_USEC=%r is not an integer: the watchdog is not fed", usec)
        return None
    return value / 1e6 if value > 0 else None
