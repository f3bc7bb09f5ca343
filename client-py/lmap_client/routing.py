"""Consistent-hash routing of episode ids over planner replicas.

Each replica (its address string, exactly as configured) owns ``vnodes`` points on a 64-bit ring at
``h(f"{address}#{i}")``, i < vnodes; an episode id belongs to the replica owning the first point at or after
``h(episode_id)`` (wrapping). ``h`` is the first 8 bytes, big-endian, of BLAKE2b-64 (``hashlib.blake2b(...,
digest_size=8)``): stable across processes, machines and Python versions, unlike the salted ``hash``. The
assignment depends only on the set of addresses (not their order) and adding a replica moves only ~1/(n+1)
of the ids, all of them onto the new one.
"""

from __future__ import annotations

import bisect
import hashlib
import uuid
from collections.abc import Iterable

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

    def node_for(self, key: str) -> str:
        if len(self.nodes) == 1:
            return self.nodes[0]
        i = bisect.bisect_left(self._keys, hash64(key))
        return self._owners[i % len(self._keys)]

    def __len__(self) -> int:
        return len(self.nodes)

    def __contains__(self, node: str) -> bool:
        return node in self.nodes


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
