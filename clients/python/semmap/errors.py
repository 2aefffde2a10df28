"""Exceptions raised by the semmap client."""

from typing import Optional

import grpc


class SemmapError(Exception):
    """A call failed on the server or on the way to it.

    Attributes:
      code: the ``grpc.StatusCode`` (e.g. ``grpc.StatusCode.NOT_FOUND``).
      details: the server's message; it names the field and the limit.
      method: the RPC that failed (``"CreateMap"``, ...).
      retry_after_ms: the server's ``retry-after-ms`` trailing metadata, when it sent one.
      request_id: the call's ``x-request-id`` as the server returned it (the id its log lines
        name), or the one sent; None when neither.
    """

    def __init__(self, code: grpc.StatusCode, details: str, method: str,
                 retry_after_ms: Optional[int] = None, request_id: Optional[str] = None):
        self.code = code
        self.details = details
        self.method = method
        self.retry_after_ms = retry_after_ms
        self.request_id = request_id
        suffix = f" (request id {request_id})" if request_id else ""
        super().__init__(f"{method}: {code.name}: {details}{suffix}")


class InvalidArgumentError(SemmapError):
    """INVALID_ARGUMENT: malformed input."""


class OutOfRangeError(SemmapError):
    """OUT_OF_RANGE: a point, origin or pose beyond the supported extent."""


class NotFoundError(SemmapError):
    """NOT_FOUND: unknown map, scan or label schema."""


class AlreadyExistsError(SemmapError):
    """ALREADY_EXISTS: CreateMap of an existing name."""


class ResourceExhaustedError(SemmapError):
    """RESOURCE_EXHAUSTED: the ingest queue stayed full through every retry."""


class UnavailableError(SemmapError):
    """UNAVAILABLE: the server is shutting down, unreachable, or its disk failed."""


class UnauthenticatedError(SemmapError):
    """UNAUTHENTICATED: the server wants a token and the call had none, or not a valid one."""


class PermissionDeniedError(SemmapError):
    """PERMISSION_DENIED: the token's scope or map patterns do not allow the call."""


_BY_CODE = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgumentError,
    grpc.StatusCode.OUT_OF_RANGE: OutOfRangeError,
    grpc.StatusCode.NOT_FOUND: NotFoundError,
    grpc.StatusCode.ALREADY_EXISTS: AlreadyExistsError,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ResourceExhaustedError,
    grpc.StatusCode.UNAVAILABLE: UnavailableError,
    grpc.StatusCode.UNAUTHENTICATED: UnauthenticatedError,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDeniedError,
}


def retry_after_ms(error: grpc.RpcError) -> Optional[int]:
    """The ``retry-after-ms`` trailing metadata of a failed call, if any."""
    trailing = getattr(error, "trailing_metadata", None)
    if trailing is None:
        return None
    for key, value in trailing() or ():
        if key == "retry-after-ms":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def request_id(error: grpc.RpcError) -> Optional[str]:
    """The ``x-request-id`` trailing metadata of a failed call, if any (the server sends the id
    in the trailers too; a streaming call's ``initial_metadata()`` would block when none came)."""
    trailing = getattr(error, "trailing_metadata", None)
    try:
        metadata = trailing() if trailing is not None else None
    except Exception:  # a call that never reached the server has none
        metadata = None
    for key, value in metadata or ():
        if key == "x-request-id":
            return value
    return None


def from_rpc_error(error: grpc.RpcError, method: str,
                   sent_request_id: Optional[str] = None) -> SemmapError:
    """The SemmapError (subclass by status code) for a failed gRPC call."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    details = (error.details() if hasattr(error, "details") else None) or str(error)
    cls = _BY_CODE.get(code, SemmapError)
    return cls(code, details, method, retry_after_ms(error),
               request_id(error) or sent_request_id)
