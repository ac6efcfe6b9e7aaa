"""Which vehicles this instance serves, as the set of live instances changes.

Pure logic (no Zenoh, no threads of its own; the clock is injected): the live
set comes in through :meth:`Ownership.set_members`, frames ask
:meth:`Ownership.serves`, and :meth:`Ownership.due` hands back the vehicles whose
handover window is over, for the caller to drop. Owners are decided by
rendezvous hashing (:mod:`magsphere.rendezvous`).

Per vehicle, one :class:`Role`; :func:`next_role` alone decides the transitions:

* ``NOT_OWNED`` -> ``OWNED`` when the vehicle hashes to this instance (a handover
  in when another instance owned it before);
* ``OWNED`` -> ``HANDING_OUT`` when it hashes to another live instance: this
  instance goes on serving it for ``window_s`` (the new owner's subscription and
  warm start settle meanwhile), and that time is counted as double-served;
* ``HANDING_OUT`` -> ``NOT_OWNED`` when the window is over (a handover out);
* ``HANDING_OUT`` -> ``OWNED`` when the live set changes back before that (the
  handover is cancelled).
"""

from __future__ import annotations

import enum
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from magsphere import rendezvous

#: Vehicles whose role is remembered (the whole fleet, every instance sees every
#: vehicle id). Beyond it a vehicle's owner is computed on every frame (about
#: N x 1 us for N instances) instead of looked up, and counted.
MAX_KNOWN_VEHICLES = 200_000


class Role(enum.Enum):
    NOT_OWNED = "not_owned"
    OWNED = "owned"
    HANDING_OUT = "handing_out"


class Event(enum.Enum):
    """What happened to a vehicle's owner (inputs of next_role)."""

    OWNER_IS_ME = "owner_is_me"
    OWNER_IS_OTHER = "owner_is_other"
    WINDOW_OVER = "window_over"


def next_role(role: Role, event: Event) -> Role:
    """The one place that decides a vehicle's role."""
    if event is Event.OWNER_IS_ME:
        return Role.OWNED
    if event is Event.OWNER_IS_OTHER:
        return Role.HANDING_OUT if role is not Role.NOT_OWNED else Role.NOT_OWNED
    # WINDOW_OVER only ends a handover
    return Role.NOT_OWNED if role is Role.HANDING_OUT else role


@dataclass(frozen=True)
class Handover:
    """A vehicle whose owner changed from this instance's point of view."""

    vehicle: str
    old_owner: str | None
    new_owner: str | None


class Ownership:
    """Roles of the vehicles seen, for instance ``me``; thread-safe.

    ``serves`` runs on transport threads for every frame: a dict lookup; the dict
    is replaced, not rebuilt in place, when the live set changes roles.
    """

    def __init__(self, me: str, window_s: float,
                 now: Callable[[], float] = time.monotonic) -> None:
        if window_s < 0:
            raise ValueError(f"handover window must be >= 0 s, got {window_s!r}")
        self.me = me
        self.window_s = window_s
        self._now = now
        self._lock = threading.Lock()
        self.members: frozenset[str] = frozenset({me})
        self._sorted: tuple[str, ...] = (me,)
        self._roles: dict[str, Role] = {}
        self._deadline: dict[str, float] = {}  # HANDING_OUT vehicle -> end of its window
        self._since: dict[str, float] = {}  # HANDING_OUT vehicle -> start of its window
        self._serve: dict[str, bool] = {}  # what serves() reads: OWNED or HANDING_OUT
        self.counters: dict[str, float] = {
            "handovers_in": 0, "handovers_out": 0, "handovers_cancelled": 0,
            "membership_changes": 0, "double_served_s": 0.0, "double_served_max_s": 0.0,
            "vehicles_over_known_cap": 0,
        }

    # ------------------------------------------------------------- frames
    def serves(self, vehicle: str) -> bool:
        """True when this instance serves ``vehicle`` now (owned or handing out)."""
        s = self._serve.get(vehicle)
        if s is not None:
            return s
        with self._lock:
            if vehicle in self._roles:
                return self._serve[vehicle]
            mine = rendezvous.owner(vehicle, self._sorted) == self.me
            if len(self._roles) >= MAX_KNOWN_VEHICLES:
                self.counters["vehicles_over_known_cap"] += 1
                return mine
            self._roles[vehicle] = Role.OWNED if mine else Role.NOT_OWNED
            # in place: a new key next to lookups on other threads is safe (one
            # bytecode under the GIL); a copy per new vehicle would be O(n^2) for a fleet
            self._serve[vehicle] = mine
            return mine

    def role(self, vehicle: str) -> Role:
        return self._roles.get(vehicle, Role.NOT_OWNED)

    # ---------------------------------------------------------- membership
    def set_members(self, members: Iterable[str]) -> list[Handover]:
        """A new live set (this instance is always in it); the vehicles whose owner changed."""
        live = frozenset(members) | {self.me}
        with self._lock:
            if live == self.members:
                return []
            before = self._sorted
            self.members = live
            self._sorted = tuple(sorted(live))
            self.counters["membership_changes"] += 1
            now = self._now()
            changes: list[Handover] = []
            for v, role in self._roles.items():
                new = rendezvous.owner(v, self._sorted)
                old = rendezvous.owner(v, before)
                if new == old and role is not Role.HANDING_OUT:
                    continue
                event = Event.OWNER_IS_ME if new == self.me else Event.OWNER_IS_OTHER
                nxt = next_role(role, event)
                if nxt is role:
                    continue
                if role is Role.NOT_OWNED:  # -> OWNED
                    self.counters["handovers_in"] += 1
                elif role is Role.HANDING_OUT:  # -> OWNED again
                    self.counters["handovers_cancelled"] += 1
                    self._end_window(v, now)
                else:  # OWNED -> HANDING_OUT
                    self._since[v] = now
                    self._deadline[v] = now + self.window_s
                self._roles[v] = nxt
                changes.append(Handover(v, old, new))
            self._rebuild()
            return changes

    def due(self) -> list[str]:
        """The vehicles whose handover window is over: no longer served from now."""
        if not self._deadline:
            return []
        now = self._now()
        with self._lock:
            over = [v for v, t in self._deadline.items() if t <= now]
            for v in over:
                self._roles[v] = next_role(self._roles[v], Event.WINDOW_OVER)
                self._end_window(v, now)
                self.counters["handovers_out"] += 1
            if over:
                self._rebuild()
        return over

    def _end_window(self, vehicle: str, now: float) -> None:
        self._deadline.pop(vehicle, None)
        served = now - self._since.pop(vehicle, now)
        c = self.counters
        c["double_served_s"] += served
        c["double_served_max_s"] = max(c["double_served_max_s"], served)

    def _rebuild(self) -> None:
        self._serve = {v: r is not Role.NOT_OWNED for v, r in self._roles.items()}

    # -------------------------------------------------------------- status
    def owned(self) -> list[str]:
        return sorted(v for v, r in self._roles.items() if r is Role.OWNED)

    def status(self) -> dict:
        with self._lock:
            roles = list(self._roles.values())
            d = dict(self.counters)
            d["instances"] = len(self.members)
        d["owned_vehicles"] = sum(1 for r in roles if r is Role.OWNED)
        d["handing_out"] = sum(1 for r in roles if r is Role.HANDING_OUT)
        d["known_vehicles"] = len(roles)
        d["handover_window_s"] = self.window_s
        return d
