#!/usr/bin/env python3
"""lmap-replicas: the replica list of a Kubernetes headless Service, for the client's consistent hashing.

    lmap-replicas lmap-server-headless.lmap.svc.cluster.local:50051   ->  10.0.1.7:50051,10.0.2.9:50051

A headless Service's DNS name resolves to one A/AAAA record per ready pod. lmap_client hashes episode ids
over an explicit address list (lmap_client.routing.HashRing), so the worker resolves the name once at
start and passes the sorted list to ``--server``. Every worker resolving at the same moment gets the same
ring; a pod that is replaced gets a new IP, which moves that replica's share of new episodes (episodes
already open there are lost with the pod anyway).
"""

from __future__ import annotations

import socket
import sys


def replicas(name_port: str) -> list[str]:
    host, _, port = name_port.rpartition(":")
    if not host or not port.isdigit():
        raise SystemExit(f"lmap-replicas: expected HOST:PORT, not {name_port!r}")
    infos = socket.getaddrinfo(host, int(port), type=socket.SOCK_STREAM)
    out = set()
    for family, _, _, _, addr in infos:
        ip = addr[0]
        out.add(f"[{ip}]:{port}" if family == socket.AF_INET6 else f"{ip}:{port}")
    return sorted(out)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit(__doc__.strip().splitlines()[2].strip())
    print(",".join(replicas(sys.argv[1])))
