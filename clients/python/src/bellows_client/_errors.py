"""One exception family for every failure, carrying the server's message."""

from __future__ import annotations

import grpc


class BellowsError(Exception):
    """A call failed. ``code`` is the gRPC status name (``"NOT_FOUND"``…),
    ``message`` what the server said."""

    def __init__(self, message: str, code: str = "UNKNOWN") -> None:
        super().__init__(message)
        self.message = message
        self.code = code

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"


class Unavailable(BellowsError):
    """The server cannot be reached, or the joint's device is not connected."""


class Unauthenticated(BellowsError):
    """No token, or one the server does not know."""


class PermissionDenied(BellowsError):
    """The token's role may not do this (e.g. a viewer uploading a calibration)."""


class NotFound(BellowsError):
    """No such joint, run or calibration version."""


class InvalidArgument(BellowsError):
    """The server refused the request's values (the message says which)."""


class FailedPrecondition(BellowsError):
    """The joint is not in a state to do this (e.g. another client holds its control lease)."""


_BY_CODE: dict[grpc.StatusCode, type[BellowsError]] = {
    grpc.StatusCode.UNAVAILABLE: Unavailable,
    grpc.StatusCode.UNAUTHENTICATED: Unauthenticated,
    grpc.StatusCode.PERMISSION_DENIED: PermissionDenied,
    grpc.StatusCode.NOT_FOUND: NotFound,
    grpc.StatusCode.INVALID_ARGUMENT: InvalidArgument,
    grpc.StatusCode.FAILED_PRECONDITION: FailedPrecondition,
}


def from_rpc(e: grpc.RpcError) -> BellowsError:
    """The BellowsError for a failed call. The sync API's errors are also
    grpc.Call, asyncio's are grpc.aio.AioRpcError; both have code() and details()."""
    code_of, details_of = getattr(e, "code", None), getattr(e, "details", None)
    code = code_of() if callable(code_of) else grpc.StatusCode.UNKNOWN
    if not isinstance(code, grpc.StatusCode):
        code = grpc.StatusCode.UNKNOWN
    details = details_of() if callable(details_of) else None
    return _BY_CODE.get(code, BellowsError)(str(details or e), code.name)
