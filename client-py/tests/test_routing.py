"""Consistent-hash routing: stable across processes, balanced, minimal movement, client routes by it; the
failover order (the next distinct replica clockwise, skipping replicas marked down) and the down marks."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest

from lmap_client.routing import HashRing, ReplicaHealth, episode_id_for, hash64, new_episode_id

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


NODES = ["a:1", "b:2", "c:3", "d:4"]


def _clockwise_owners(ring: HashRing, key: str) -> list[str]:
    """Owners of the ring's points read clockwise from h(key) (an independent walk over all the points)."""
    h = hash64(key)
    points = sorted((hash64(f"{n}#{i}"), n) for n in ring.nodes for i in range(ring.vnodes))
    after = [n for p, n in points if p >= h]
    return after + [n for p, n in points if p < h]


def test_preference_is_the_clockwise_order_of_first_meeting():
    ring = HashRing(NODES)
    for key in IDS[:300]:
        pref = ring.preference(key)
        assert sorted(pref) == sorted(NODES)  # every node once
        assert pref[0] == ring.node_for(key)
        assert pref == list(dict.fromkeys(_clockwise_owners(ring, key)))
    assert HashRing(["solo:1"]).preference("x") == ["solo:1"]


def test_next_node_is_the_next_distinct_node_clockwise_skipping_down_ones():
    ring = HashRing(NODES)
    for key in IDS[:300]:
        pref = ring.preference(key)
        owner = pref[0]
        assert ring.next_node(key, owner) == pref[1]
        assert ring.next_node(key, pref[1]) == pref[2]
        assert ring.next_node(key, pref[-1]) == owner  # it wraps round
        assert ring.next_node(key, owner, skip={pref[1]}) == pref[2]
        assert ring.next_node(key, owner, skip={pref[1], pref[2]}) == pref[3]
        assert ring.next_node(key, owner, skip=set(pref[1:])) is None  # nobody left
        # with the failed replica down, the ring routes new episodes where the failover goes
        assert ring.node_for(key, down={owner}) == pref[1]
        assert ring.node_for(key, down={owner, pref[1]}) == pref[2]
        assert ring.node_for(key, down=set(NODES)) == owner  # all down: the owner still
        others = [n for n in NODES if n != owner]
        assert ring.node_for(key, down={others[0]}) == owner  # a down replica that is not its owner: no change
    assert HashRing(["solo:1"]).next_node("x", "solo:1") is None
    with pytest.raises(ValueError):
        ring.next_node("x", "z:9")


@pytest.mark.parametrize("dead", NODES)
def test_failover_goes_where_the_ring_without_the_dead_node_routes(dead):
    # The next distinct node clockwise is the owner on the ring that lost the dead node: the failover target is
    # consistent with the ring a client without that replica would build, and only the dead node's ids move.
    ring, without = HashRing(NODES), HashRing([n for n in NODES if n != dead])
    for key in IDS[:2000]:
        if ring.node_for(key) == dead:
            assert ring.next_node(key, dead) == without.node_for(key)
        else:
            assert ring.node_for(key, down={dead}) == ring.node_for(key) == without.node_for(key)


def test_failover_spreads_the_dead_nodes_ids_over_the_others():
    ring = HashRing(NODES)
    moved = Counter(ring.next_node(k, "a:1") for k in IDS if ring.node_for(k) == "a:1")
    assert set(moved) == {"b:2", "c:3", "d:4"}  # not all onto one neighbour (vnodes)
    assert min(moved.values()) > 0.15 * sum(moved.values())


def test_replica_health_marks_down_for_a_while_then_probes():
    now = [100.0]
    health = ReplicaHealth(down_s=5.0, clock=lambda: now[0])
    assert health.needs_check("a:1") and not health.reached("a:1") and not health.is_down("a:1")
    health.mark_up("a:1")
    assert not health.needs_check("a:1") and health.reached("a:1")
    health.mark_down("a:1")
    assert health.is_down("a:1") and health.down() == {"a:1"} and health.needs_check("a:1")
    now[0] += 4.9
    assert health.is_down("a:1")
    now[0] += 0.2  # past down_s: routed to again, but its next call checks that it connects first (the probe)
    assert not health.is_down("a:1") and health.down() == set() and health.needs_check("a:1")
    health.mark_down("a:1")  # the probe failed: down again
    assert health.is_down("a:1")
    health.mark_up("a:1")  # the probe connected
    assert not health.is_down("a:1") and not health.needs_check("a:1")
