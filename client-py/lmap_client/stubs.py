"""The generated gRPC stubs of ``proto/lmap/v1/planner.proto``: ``from lmap_client.stubs import pb, pb_grpc``.

Importing this module generates (or regenerates, when the .proto changed) ``lmap_client/proto/`` first; see
``lmap_client._protogen``.
"""

from __future__ import annotations

from . import _protogen

_protogen.ensure()

from .proto import planner_pb2 as pb
from .proto import planner_pb2_grpc as pb_grpc

__all__ = ["pb", "pb_grpc"]
