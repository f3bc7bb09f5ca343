"""Typed errors of the planner client, one per gRPC status code family.

Every exception carries ``code`` (a ``grpc.StatusCode``), ``message`` (the status details; the server's always
names the offending field, "observation: ..."), and the two trailing-metadata entries of the wire contract,
``field`` (``lmap-error-field``) and ``reason`` (``lmap-error-reason``: unknown | ended | expired | evicted for
NOT_FOUND, busy for FAILED_PRECONDITION), each "" when the server sent none. ``replica`` is the address of
the server that answered and ``method`` the RPC.

Status code -> exception (``error_class``):

=====================  ==========================================================
CANCELLED              Cancelled
UNKNOWN                ServerError
INVALID_ARGUMENT       InvalidArgument
DEADLINE_EXCEEDED      DeadlineExceeded
NOT_FOUND              EpisodeNotFound (``.reason`` unknown/ended/expired/evicted)
ALREADY_EXISTS         EpisodeExists
PERMISSION_DENIED      PermissionDenied (an Unauthenticated)
RESOURCE_EXHAUSTED     ResourceExhausted
FAILED_PRECONDITION    EpisodeBusy if reason == "busy", else FailedPrecondition
ABORTED                Aborted
OUT_OF_RANGE           OutOfRange (an InvalidArgument)
UNIMPLEMENTED          Unimplemented (a ServerError)
INTERNAL               ServerError
UNAVAILABLE            Unavailable
DATA_LOSS              ServerError
UNAUTHENTICATED        Unauthenticated
=====================  ==========================================================
"""

from __future__ import annotations

from typing import Any

import grpc

FIELD_KEY = "lmap-error-field"
REASON_KEY = "lmap-error-reason"


class LmapError(Exception):
    """A failed planner call: gRPC status code, message, and the server's field/reason metadata."""

    def __init__(self, code: grpc.StatusCode, message: str = "", field: str = "", reason: str = "",
                 replica: str = "", method: str = ""):
        self.code = code
        self.message = message
        self.field = field
        self.reason = reason
        self.replica = replica
        self.method = method
        super().__init__(self._text())

    def _text(self) -> str:
        parts = [f"{self.code.name}: {self.message}" if self.message else self.code.name]
        extra = [f"{k}={v}" for k, v in (("field", self.field), ("reason", self.reason), ("method", self.method),
                                          ("replica", self.replica)) if v]
        if extra:
            parts.append(f"({', '.join(extra)})")
        return " ".join(parts)

    def __reduce__(self) -> tuple[type[LmapError], tuple[grpc.StatusCode, str, str, str, str, str]]:
        # picklable across farm worker processes
        return (self.__class__, (self.code, self.message, self.field, self.reason, self.replica, self.method))


class InvalidArgument(LmapError):
    """A request field is malformed or outside the server's Limits (``.field`` names it)."""


class OutOfRange(InvalidArgument):
    pass


class EpisodeNotFound(LmapError):
    """The episode id is not (or no longer) open: ``.reason`` is unknown, ended, expired or evicted."""


class ModelNotFound(LmapError):
    """NOT_FOUND on ``model``: the server serves no model of that name (the message lists those it serves)."""


class EpisodeExists(LmapError):
    """StartEpisode with a client-chosen id that is already open."""


class FailedPrecondition(LmapError):
    pass


class EpisodeBusy(FailedPrecondition):
    """Another Act of the same episode is in flight (at most one at a time)."""


class Aborted(LmapError):
    pass


class ResourceExhausted(LmapError):
    """Too many sessions, tree nodes, a message too large, or the server is shedding load."""


class DeadlineExceeded(LmapError):
    pass


class Unavailable(LmapError):
    """The server could not be reached (or is shutting down)."""


class Cancelled(LmapError):
    pass


class Unauthenticated(LmapError):
    """Missing or wrong bearer token."""


class PermissionDenied(Unauthenticated):
    pass


class ServerError(LmapError):
    """INTERNAL, UNKNOWN, DATA_LOSS: a server-side failure."""


class Unimplemented(ServerError):
    """The server does not implement the RPC (version mismatch)."""


_BY_CODE: dict[grpc.StatusCode, type[LmapError]] = {
    grpc.StatusCode.CANCELLED: Cancelled,
    grpc.StatusCode.UNKNOWN: ServerError,
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.NOT_FOUND: EpisodeNotFound,
    grpc.StatusCode.ALREADY_EXISTS: EpisodeExists,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhausted,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
    grpc.StatusCode.ABORTED: Aborted,
    grpc.StatusCode.OUT_OF_RANGE: OutOfRange,
    grpc.StatusCode.UNIMPLEMENTED: Unimplemented,
    grpc.StatusCode.INTERNAL: ServerError,
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.DATA_LOSS: ServerError,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
}
_BY_VALUE: dict[int, grpc.StatusCode] = {c.value[0]: c for c in grpc.StatusCode}


def error_class(code: grpc.StatusCode, reason: str = "", field: str = "") -> type[LmapError]:
    if code == grpc.StatusCode.FAILED_PRECONDITION and reason == "busy":
        return EpisodeBusy
    if code == grpc.StatusCode.NOT_FOUND and field == "model":
        return ModelNotFound
    return _BY_CODE.get(code, ServerError)


def make_error(code: grpc.StatusCode | int, message: str = "", field: str = "", reason: str = "",
               replica: str = "", method: str = "") -> LmapError:
    """The typed exception of a status (``code`` may be the numeric google.rpc.Code, as in StreamError)."""
    if not isinstance(code, grpc.StatusCode):
        code = _BY_VALUE.get(int(code), grpc.StatusCode.UNKNOWN)
    return error_class(code, reason, field)(code, message, field, reason, replica, method)


def _metadata_value(metadata: Any, key: str) -> str:
    for item in metadata or ():
        k, v = (item.key, item.value) if hasattr(item, "key") else item
        if k == key:
            return v.decode() if isinstance(v, bytes) else str(v)
    return ""


def from_rpc_error(err: grpc.RpcError, replica: str = "", method: str = "") -> LmapError:
    """Convert a grpc.RpcError (sync) into the typed exception, reading the lmap-error-* trailers."""
    code = err.code() if hasattr(err, "code") else grpc.StatusCode.UNKNOWN
    details = err.details() if hasattr(err, "details") else str(err)
    trailers = err.trailing_metadata() if hasattr(err, "trailing_metadata") else ()
    return make_error(code or grpc.StatusCode.UNKNOWN, details or "", _metadata_value(trailers, FIELD_KEY),
                      _metadata_value(trailers, REASON_KEY), replica, method)


__all__ = [
    "Aborted", "Cancelled", "DeadlineExceeded", "EpisodeBusy", "EpisodeExists", "EpisodeNotFound",
    "FailedPrecondition", "InvalidArgument", "LmapError", "OutOfRange", "PermissionDenied", "ResourceExhausted",
    "ServerError", "Unauthenticated", "Unavailable", "Unimplemented", "error_class", "from_rpc_error", "make_error",
]
