"""Consistent-hash routing of episode ids over planner replicas.

Each replica (its address string, exactly as configured) owns ``vnodes`` points on a 64-bit ring at
``h(f"{address}#{i}")``, i < vnodes; an episode id belongs to the replica owning the first point at or after
``h(episode_id)`` (wrapping). ``h`` is the first 8 bytes, big-endian, of BLAKE2b-64 (``hashlib.blake2b(...,
digest_size=8)``): stable across processes, machines and Python versions, unlike the salted ``hash``. The
assignment depends only on the set of addresses (not their order) and adding a replica moves only ~1/(n+1)
of the ids, all of them onto the new one.

Failover order: walking clockwise from ``h(episode_id)`` meets every replica; the order in which they are met
first (``HashRing.preference``: the owner, then the next distinct replica, ...) is where the episode goes when
the replica holding it fails (``HashRing.next_node``), skipping replicas marked down (``ReplicaHealth``: a
replica that failed is down for ``down_s`` seconds, then probed by its next call).
"""

from __future__ import annotations

import bisect
import hashlib
import threading
import time
import uuid
from collections.abc import Callable, Collection, Iterable

DEFAULT_VNODES = 160


def hash64(text: str) -> int:
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "big")


class HashRing:
    """A consistent-hash ring with virtual nodes over replica addresses."""

    def __init__(self, nodes: Iterable[str], vnodes: int = DEFAULT_VNODES):
        self.nodes: list[str] = sorted(dict.fromkeys(nodes))
        if not self.nodes:
            raise ValueError("HashRing needs at least one node")
        if vnodes < 1:
            raise ValueError(f"vnodes must be >= 1, not {vnodes}")
        self.vnodes = vnodes
        points = sorted((hash64(f"{node}#{i}"), node) for node in self.nodes for i in range(vnodes))
        self._keys = [p for p, _ in points]
        self._owners = [n for _, n in points]

    def node_for(self, key: str, down: Collection[str] = ()) -> str:
        """The replica of ``key``: the owner of the first point at or after h(key), or with ``down`` the first
        replica of ``preference(key)`` not in it (the owner again when every replica is down)."""
        if len(self.nodes) == 1:
            return self.nodes[0]
        if down:
            return next((n for n in self.preference(key) if n not in down), self.node_for(key))
        i = bisect.bisect_left(self._keys, hash64(key))
        return self._owners[i % len(self._keys)]

    def preference(self, key: str) -> list[str]:
        """Every replica once, in the order a clockwise walk from h(key) first meets them: the owner first."""
        if len(self.nodes) == 1:
            return list(self.nodes)
        start = bisect.bisect_left(self._keys, hash64(key))
        order: dict[str, None] = {}
        for j in range(len(self._keys)):
            order.setdefault(self._owners[(start + j) % len(self._keys)])
            if len(order) == len(self.nodes):
                break
        return list(order)

    def next_node(self, key: str, after: str, skip: Collection[str] = ()) -> str | None:
        """The replica that takes ``key`` over from ``after``: the next distinct replica clockwise, i.e. the one
        after ``after`` in ``preference(key)`` (wrapping round), skipping ``skip`` (replicas marked down, or
        already tried); None when no other replica is left."""
        order = self.preference(key)
        if after not in order:
            raise ValueError(f"{after!r} is not one of the ring's nodes {self.nodes}")
        i = order.index(after)
        for node in order[i + 1:] + order[:i]:
            if node not in skip:
                return node
        return None

    def __len__(self) -> int:
        return len(self.nodes)

    def __contains__(self, node: str) -> bool:
        return node in self.nodes


class ReplicaHealth:
    """What one client knows of its replicas: which it has reached, and which it marked down until when.

    A replica is *marked down* for ``down_s`` seconds when it could not be reached (connection refused or no
    answer at first contact or at a probe, or the retries of an idempotent call gave up on UNAVAILABLE).
    While down, routing skips it (``down()``). After that it is routed to again, but its next call first
    checks that it connects (``needs_check``): that is the probe; a failed probe marks it down again. A
    replica never reached yet is checked the same way, so that a wrong address fails fast. Thread-safe.
    """

    def __init__(self, down_s: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.down_s = down_s
        self._clock = clock
        self._lock = threading.Lock()
        self._reached: set[str] = set()
        self._down_until: dict[str, float] = {}

    def needs_check(self, replica: str) -> bool:
        """Whether a call to ``replica`` should first check that it connects: never reached, or marked down."""
        with self._lock:
            return replica not in self._reached or replica in self._down_until

    def reached(self, replica: str) -> bool:
        with self._lock:
            return replica in self._reached

    def is_down(self, replica: str) -> bool:
        with self._lock:
            until = self._down_until.get(replica)
            return until is not None and self._clock() < until

    def down(self) -> set[str]:
        """The replicas marked down now."""
        now = self._clock()
        with self._lock:
            return {r for r, until in self._down_until.items() if now < until}

    def mark_down(self, replica: str) -> None:
        with self._lock:
            self._down_until[replica] = self._clock() + self.down_s

    def mark_up(self, replica: str) -> None:
        with self._lock:
            self._reached.add(replica)
            self._down_until.pop(replica, None)


def new_episode_id(prefix: str = "") -> str:
    """A fresh client-side episode id (uuid4 hex, 32 chars of [0-9a-f], valid under the proto's charset)."""
    return prefix + uuid.uuid4().hex


def episode_id_for(ring: HashRing, node: str, prefix: str = "", max_tries: int = 10_000) -> str:
    """A fresh episode id that the ring routes to ``node`` (for streams bound to one replica)."""
    if node not in ring:
        raise ValueError(f"{node!r} is not one of the ring's nodes {ring.nodes}")
    for _ in range(max_tries):
        eid = new_episode_id(prefix)
        if ring.node_for(eid) == node:
            return eid
    raise RuntimeError(f"no episode id routed to {node!r} in {max_tries} tries")
