"""bellows-client: the Python client of a bellows server.

    from bellows_client import Client

    with Client("127.0.0.1:50051") as c:
        print(c.pose("joint0").overall.u_deg)

The asyncio twin, with the same names, is ``bellows_client.aio``.
"""

from ._columns import column_names
from ._errors import (
    BellowsError,
    FailedPrecondition,
    InvalidArgument,
    NotFound,
    PermissionDenied,
    Unauthenticated,
    Unavailable,
)
from ._types import (
    Bend,
    Calibration,
    CalibrationInfo,
    CaptureProgress,
    ExportSummary,
    FitReport,
    FitResult,
    Gap,
    Joint,
    Pose,
    Quality,
    RawChannel,
    RawSample,
    ReEstimate,
    Run,
    RunEvent,
    SafeState,
    Tick,
)
from .client import Calibrations, Client, Control, ControlSession, Runs

__version__ = "0.1.0"

__all__ = [
    "BellowsError",
    "Bend",
    "Calibration",
    "CalibrationInfo",
    "Calibrations",
    "CaptureProgress",
    "Client",
    "Control",
    "ControlSession",
    "ExportSummary",
    "FailedPrecondition",
    "FitReport",
    "FitResult",
    "Gap",
    "InvalidArgument",
    "Joint",
    "NotFound",
    "PermissionDenied",
    "Pose",
    "Quality",
    "RawChannel",
    "RawSample",
    "ReEstimate",
    "Run",
    "RunEvent",
    "Runs",
    "SafeState",
    "Tick",
    "Unauthenticated",
    "Unavailable",
    "column_names",
]
