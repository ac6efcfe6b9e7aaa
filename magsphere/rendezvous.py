"""Rendezvous (highest-random-weight) hashing: which instance owns which vehicle.

Every instance that sees the same set of live instances computes the same owner
for every vehicle, with no coordinator: the owner of a vehicle is the instance
with the highest weight ``hash(instance, vehicle)``. When an instance joins, it
takes exactly the vehicles it now out-weighs everywhere (about 1/N of them);
when one leaves, only its own vehicles move, each to its second-highest weight.
No other vehicle changes owner.

The hash is BLAKE2b over the UTF-8 bytes (stable across processes, machines and
Python versions; Python's ``hash()`` of a str is salted per process and would
give every instance a different answer).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

#: Separates the instance id from the vehicle id in the hashed bytes. Neither id
#: may contain it (ids are Zenoh key chunks: no NUL), so ("a", "bc") and ("ab", "c")
#: never hash the same bytes.
_SEP = b"\x00"


def weight(instance: str, vehicle: str) -> int:
    """The 64-bit weight of ``instance`` for ``vehicle`` (deterministic)."""
    h = hashlib.blake2b(instance.encode() + _SEP + vehicle.encode(), digest_size=8)
    return int.from_bytes(h.digest(), "big")


def owner(vehicle: str, instances: Iterable[str]) -> str | None:
    """The instance owning ``vehicle`` among ``instances`` (None when there is none).

    Ties (a 64-bit collision) go to the larger instance id, so the answer never
    depends on the order of ``instances``.
    """
    best: tuple[int, str] | None = None
    for inst in instances:
        w = (weight(inst, vehicle), inst)
        if best is None or w > best:
            best = w
    return None if best is None else best[1]


def assignment(vehicles: Iterable[str], instances: Iterable[str]) -> dict[str, str | None]:
    """vehicle -> owning instance, for every vehicle."""
    live = sorted(set(instances))
    return {v: owner(v, live) for v in vehicles}


def moved(vehicles: Iterable[str], before: Iterable[str],
          after: Iterable[str]) -> dict[str, tuple[str | None, str | None]]:
    """The vehicles whose owner differs between two live sets: vehicle -> (old, new)."""
    b, a = sorted(set(before)), sorted(set(after))
    out: dict[str, tuple[str | None, str | None]] = {}
    for v in vehicles:
        old, new = owner(v, b), owner(v, a)
        if old != new:
            out[v] = (old, new)
    return out
