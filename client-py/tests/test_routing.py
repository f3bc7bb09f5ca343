"""Consistent-hash routing: stable across processes, balanced, minimal movement, client routes by it."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from lmap_client.routing import HashRing, episode_id_for, hash64, new_episode_id

IDS = [f"episode-{i}" for i in range(20_000)]


def test_hash_is_blake2b_and_fixed():
    # Golden values: a change of the hash (or of the vnode naming) reshuffles every routed episode.
    assert hash64("lmap") == 13250841382269903207
    ring = HashRing(["a:1", "b:2", "c:3"])
    assert [ring.node_for(f"ep-{i}") for i in range(8)] == ["c:3", "c:3", "a:1", "a:1", "a:1", "a:1", "b:2", "c:3"]


def test_assignment_is_stable_across_processes_and_order():
    nodes = ["h1:50051", "h2:50051", "h3:50051"]
    ring, reversed_ring = HashRing(nodes), HashRing(list(reversed(nodes)))
    here = [ring.node_for(i) for i in IDS[:200]]
    assert here == [reversed_ring.node_for(i) for i in IDS[:200]]
    code = ("from lmap_client.routing import HashRing; r = HashRing(['h1:50051','h2:50051','h3:50051']); "
            "print(','.join(r.node_for(f'episode-{i}') for i in range(200)))")
    for salt in ("1", "12345"):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             env={**os.environ, "PYTHONHASHSEED": salt}).stdout.strip()
        assert out.split(",") == here


@pytest.mark.parametrize("n", [2, 3, 4])
def test_roughly_balanced(n):
    nodes = [f"10.0.0.{i}:50051" for i in range(n)]
    ring = HashRing(nodes)
    counts = Counter(ring.node_for(i) for i in IDS)
    shares = np.array([counts[x] for x in nodes]) / len(IDS)
    assert set(counts) == set(nodes)
    assert np.all(np.abs(shares - 1 / n) < 0.25 / n), shares  # within 25% of a fair share


@pytest.mark.parametrize("n", [2, 3])
def test_adding_a_server_moves_few_ids_and_only_to_it(n):
    nodes = [f"10.0.0.{i}:50051" for i in range(n)]
    before = HashRing(nodes)
    after = HashRing([*nodes, "10.0.0.9:50051"])
    moved = [i for i in IDS if before.node_for(i) != after.node_for(i)]
    assert all(after.node_for(i) == "10.0.0.9:50051" for i in moved)
    frac = len(moved) / len(IDS)
    assert 0.5 / (n + 1) < frac < 1.5 / (n + 1), frac  # ~1/(n+1); a modulo hash would move ~n/(n+1)


def test_ids_and_ids_for_a_node():
    eid = new_episode_id()
    assert len(eid) == 32 and all(c in "0123456789abcdef" for c in eid)
    ring = HashRing(["a:1", "b:2", "c:3"])
    for node in ring.nodes:
        assert ring.node_for(episode_id_for(ring, node)) == node
    with pytest.raises(ValueError):
        episode_id_for(ring, "z:9")
    with pytest.raises(ValueError):
        HashRing([])


def test_client_routes_episodes_by_the_ring(fixture_servers):
    from lmap_client.client import PlannerClient

    servers = fixture_servers(3)
    addrs = [s.address for s in servers]
    client = PlannerClient(",".join(addrs))
    seen = Counter()
    for _ in range(30):
        with client.episode(seed=1) as ep:
            assert ep.replica == client.ring.node_for(ep.id)
            ep.act(np.zeros(3))
            seen[ep.replica] += 1
            # the episode lives on its replica only
            owner = servers[addrs.index(ep.replica)].servicer
            assert ep.id in owner.episodes
            assert all(ep.id not in s.servicer.episodes for s in servers if s.servicer is not owner)
    assert len(seen) == 3
    assert set(client.get_model_infos()) == set(addrs)
    # a stream bound to one replica draws ids that route to it
    with client.stream(addrs[1]) as st, st.episode(seed=2) as ep:
        assert client.ring.node_for(ep.id) == addrs[1]
        ep.act(np.zeros(3))
    client.close()
    with pytest.raises(ValueError):
        PlannerClient(addrs, client_episode_ids=False)
