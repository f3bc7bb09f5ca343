#!/usr/bin/env python3
"""lmap-healthcheck: a grpc_health_probe in Python (``grpc.health.v1.Health/Check``).

    lmap-healthcheck [--service lmap.v1.Planner] [--timeout 2] [--wait SECONDS] [ADDR ...]

With no ADDR it probes the server of this container: $LMAP_LISTEN (0.0.0.0/[::] read as loopback),
else 127.0.0.1:50051.

Exit status 0 when every ADDR answers SERVING, 1 otherwise (NOT_SERVING while warming up or draining, no
answer, wrong service), 2 on bad arguments. ``--wait S`` retries every half second for up to S seconds
(the worker waits for its servers with it).

Used as the server image's HEALTHCHECK (there it runs on Debian's python3-grpcio), by compose, and by
the worker image (with PyPI's grpcio). It needs only ``grpcio``: when ``grpc_health`` (the
grpcio-health-checking package) is importable its stubs are used, otherwise the two one-field messages
are encoded by hand (HealthCheckRequest{service=1: string}, HealthCheckResponse{status=1: enum}).
Kubernetes does not need it: its native ``grpc:`` probes speak the same protocol.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

STATUS_NAMES = {0: "UNKNOWN", 1: "SERVING", 2: "NOT_SERVING", 3: "SERVICE_UNKNOWN"}


def _encode_request(service: str) -> bytes:
    raw = service.encode()
    if len(raw) > 127:
        raise ValueError("service name too long")
    return (b"\x0a" + bytes([len(raw)]) + raw) if raw else b""


def _decode_status(raw: bytes) -> int:
    # HealthCheckResponse: field 1, varint (tag 0x08); an empty message is UNKNOWN (0).
    return raw[1] if len(raw) >= 2 and raw[0] == 0x08 else 0


def check(address: str, service: str = "lmap.v1.Planner", timeout: float = 2.0) -> int:
    """The ServingStatus of ``service`` at ``address`` (1 = SERVING); raises grpc.RpcError when no answer."""
    import grpc

    with grpc.insecure_channel(address) as channel:
        try:
            from grpc_health.v1 import health_pb2, health_pb2_grpc
        except ImportError:
            call = channel.unary_unary("/grpc.health.v1.Health/Check", request_serializer=lambda b: b,
                                       response_deserializer=lambda b: b)
            return _decode_status(call(_encode_request(service), timeout=timeout))
        stub = health_pb2_grpc.HealthStub(channel)
        return int(stub.Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout).status)


def local_address(listen: str) -> str:
    """The loopback address to probe for a server listening on ``listen`` (e.g. 0.0.0.0:50051)."""
    if not listen:
        return "127.0.0.1:50051"
    host, _, port = listen.rpartition(":")
    if host in ("", "0.0.0.0", "[::]", "::"):
        host = "127.0.0.1"
    return f"{host}:{port}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="lmap-healthcheck", description="grpc.health.v1 probe")
    p.add_argument("addresses", nargs="*", metavar="ADDR", help="host:port (comma-separated lists are split)")
    p.add_argument("--service", default="lmap.v1.Planner", help="service to ask about ('' = the whole server)")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds per Check call")
    p.add_argument("--wait", type=float, default=0.0, help="retry for up to this many seconds")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    addresses = [a.strip() for item in args.addresses for a in item.split(",") if a.strip()]
    if not args.addresses:
        addresses = [local_address(os.environ.get("LMAP_LISTEN", ""))]
    if not addresses:
        p.error("no address")
    deadline = time.monotonic() + args.wait
    while True:
        bad = []
        for addr in addresses:
            try:
                status = check(addr, args.service, args.timeout)
            except Exception as e:  # noqa: BLE001  (grpc.RpcError, or grpc missing: both mean "not healthy")
                details = e.details() if callable(getattr(e, "details", None)) else str(e)
                bad.append(f"{addr}: {type(e).__name__}: {details}")
                continue
            if status != 1:
                bad.append(f"{addr}: {STATUS_NAMES.get(status, status)}")
        if not bad:
            if not args.quiet:
                print("SERVING: " + ", ".join(addresses))
            return 0
        if time.monotonic() >= deadline:
            print("not serving: " + "; ".join(bad), file=sys.stderr)
            return 1
        time.sleep(0.5)


if __name__ == "__main__":
    sys.exit(main())
