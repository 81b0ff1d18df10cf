"""What the sync and asyncio clients share: requests built from Python
values, and the resuming streams' bookkeeping. No I/O here."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, Union

import grpc

from ._errors import BellowsError, InvalidArgument, NotFound, PermissionDenied, Unauthenticated, Unavailable
from ._proto.bellows.v1 import calibration_pb2, control_pb2, joint_pb2, runs_pb2
from ._types import Gap, Pose, RawSample, to_duration, to_timestamp

U64_MAX = 2**64 - 1

# A refusal is final; anything else (the server restarting, the network) is retried.
FINAL = (NotFound, InvalidArgument, Unauthenticated, PermissionDenied)

Document = Union[dict[str, Any], str, "os.PathLike[str]"]
"""A calibration document: a dict, JSON text, or the path of a JSON file."""

_POLICIES = {"latest": joint_pb2.DELIVERY_POLICY_LATEST_ONLY, "queue": joint_pb2.DELIVERY_POLICY_QUEUE}
_FEEDBACK = {"inductance": control_pb2.FEEDBACK_SOURCE_INDUCTANCE, "imu": control_pb2.FEEDBACK_SOURCE_IMU}
_STATES = {
    "running": runs_pb2.RUN_STATE_RUNNING,
    "completed": runs_pb2.RUN_STATE_COMPLETED,
    "interrupted": runs_pb2.RUN_STATE_INTERRUPTED,
    "failed": runs_pb2.RUN_STATE_FAILED,
}
EXPORT_FORMATS = ("mcap", "csv", "parquet")


def invalid(msg: str) -> InvalidArgument:
    return InvalidArgument(msg, "INVALID_ARGUMENT")


def retryable(e: BellowsError) -> bool:
    return not isinstance(e, FINAL)


def stream_pose_request(
    joint: str, max_rate_hz: float | None, policy: str, queue_depth: int, last: tuple[int, int] | None
) -> joint_pb2.StreamPoseRequest:
    if policy not in _POLICIES:
        raise invalid(f"policy {policy!r}: one of {sorted(_POLICIES)}")
    if max_rate_hz is not None and not (math.isfinite(max_rate_hz) and max_rate_hz > 0):
        raise invalid(f"max_rate_hz {max_rate_hz}: above 0, or None for every pose")
    req = joint_pb2.StreamPoseRequest(
        joint=joint, max_rate_hz=max_rate_hz or 0.0, policy=_POLICIES[policy], queue_depth=queue_depth
    )
    if last is not None:
        req.resume.CopyFrom(joint_pb2.ResumePoint(epoch=last[0], last_sequence=last[1]))
    return req


class PoseResume:
    """Where a pose stream is, so that a new call resumes after it, as
    ``bellows pose --follow`` does (the server backfills from its ring or
    the run log, and sends a Gap for what it cannot)."""

    def __init__(self, resume: bool) -> None:
        self.resume = resume
        self.last: tuple[int, int] | None = None

    def item(self, m: joint_pb2.StreamPoseResponse) -> Pose | Gap | None:
        which = m.WhichOneof("event")
        if which == "pose":
            self.last = (m.pose.epoch, m.pose.sequence)
            return Pose.of(m.pose, m.missed)
        if which == "gap":
            g = m.gap
            if g.last_sequence == U64_MAX:
                self.last = None  # a new epoch: start at its newest pose
            elif self.last is not None:
                self.last = (self.last[0], g.last_sequence)
            return Gap(g.first_sequence, g.last_sequence, g.reason)
        return None

    def point(self) -> tuple[int, int] | None:
        return self.last if self.resume else None

    def items(self, m: joint_pb2.StreamPoseResponse) -> list[Pose | Gap]:
        item = self.item(m)
        return [] if item is None else [item]


class RawResume:
    """StreamRaw has no resume point: after a reconnection, what was lost
    is reported as a Gap computed from the sequence numbers."""

    def __init__(self, decimation: int, joint: str = "joint0") -> None:
        self.joint = joint
        self.decimation = decimation
        self.step = max(decimation, 1)
        self.last: tuple[int, int] | None = None
        self.reconnected = False
        self._opened = False

    def request(self) -> joint_pb2.StreamRawRequest:
        """The request of the next call; every call after the first is a reconnection."""
        self.reconnected = self.reconnected or self._opened
        self._opened = True
        return joint_pb2.StreamRawRequest(joint=self.joint, decimation=self.decimation)

    def items(self, r: joint_pb2.StreamRawResponse) -> list[RawSample | Gap]:
        out: list[RawSample | Gap] = []
        if self.reconnected and self.last is not None:
            epoch, seq = self.last
            if r.epoch != epoch:
                out.append(Gap(seq + 1, U64_MAX, "server restarted"))
            elif r.sequence > seq + self.step:
                out.append(Gap(seq + 1, r.sequence - 1, "stream reconnected"))
        self.reconnected = False
        self.last = (r.epoch, r.sequence)
        out.append(RawSample.of(r))
        return out


class Follow:
    """When a stream that ended or broke is opened again (the server
    restarting, the network): with backoff from 50 ms to 1 s, for as long as
    `patience_s` passes without a message; never after a refusal, and not at
    all when `reconnects` is false."""

    def __init__(self, what: str, address: str, patience_s: float, reconnects: bool) -> None:
        self.what, self.address, self.patience_s, self.reconnects = what, address, patience_s, reconnects
        self.progressed()

    def progressed(self) -> None:
        """A message arrived: patience and backoff start again."""
        self._backoff = 0.05
        self._deadline = time.monotonic() + self.patience_s

    def after(self, error: BellowsError | None) -> float | None:
        """Seconds to wait before opening the stream again, or None when it is
        over; raises `error` (or Unavailable, once patience runs out) when the
        stream is given up."""
        expired = time.monotonic() >= self._deadline
        if error is not None and (not self.reconnects or not retryable(error) or expired):
            raise error
        if not self.reconnects:
            return None
        if expired:
            raise Unavailable(f"no {self.what} stream from {self.address} for {self.patience_s} s", "UNAVAILABLE")
        delay, self._backoff = self._backoff, min(self._backoff * 2, 1.0)
        return delay


def read_request(run_id: int, start: datetime | None, end: datetime | None, every: int) -> runs_pb2.ReadRunRequest:
    if every < 1:
        raise invalid(f"every {every}: 1 or more")
    req = runs_pb2.ReadRunRequest(run_id=run_id, every=every, columnar=True)
    if start is not None:
        req.from_time.CopyFrom(to_timestamp(start))
    if end is not None:
        req.to_time.CopyFrom(to_timestamp(end))
    return req


def list_request(
    joint: str | None,
    label: str | None,
    state: str | None,
    start_after: datetime | None,
    start_before: datetime | None,
    page_token: str,
) -> runs_pb2.ListRunsRequest:
    if state is not None and state not in _STATES:
        raise invalid(f"state {state!r}: one of {sorted(_STATES)}")
    req = runs_pb2.ListRunsRequest(
        joint=joint or "",
        label=label or "",
        state=_STATES[state] if state else runs_pb2.RUN_STATE_UNSPECIFIED,
        page_size=1000,
        page_token=page_token,
    )
    if start_after is not None:
        req.start_after.CopyFrom(to_timestamp(start_after))
    if start_before is not None:
        req.start_before.CopyFrom(to_timestamp(start_before))
    return req


def export_format(fmt: str) -> str:
    if fmt not in EXPORT_FORMATS:
        raise invalid(f"format {fmt!r}: one of {', '.join(EXPORT_FORMATS)}")
    return fmt


def partial(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """The file and the ``.partial`` it is written to first, so that a failed
    export never leaves a file that looks complete."""
    p = Path(path)
    return p, p.with_name(p.name + ".partial")


def document_json(doc: Document) -> str:
    """A calibration document as JSON text (checked to parse)."""
    if isinstance(doc, dict):
        return json.dumps(doc)
    if isinstance(doc, str) and doc.lstrip().startswith("{"):
        text = doc
    else:
        try:
            text = Path(doc).read_text()
        except OSError as e:
            raise invalid(f"reading the calibration document {doc}: {e}") from e
    try:
        json.loads(text)
    except ValueError as e:
        raise invalid(f"the calibration document is not JSON: {e}") from e
    return text


def parse_document(text: str) -> dict[str, Any]:
    doc = json.loads(text)
    if not isinstance(doc, dict):
        raise BellowsError("the server sent a calibration document that is not a JSON object", "INTERNAL")
    return doc


def fit_request(
    joint: str, runs: Sequence[int], holdout: Sequence[int] | float | None, activate: bool, force: bool
) -> calibration_pb2.FitCalibrationRequest:
    if not runs:
        raise invalid("fit needs at least one run")
    req = calibration_pb2.FitCalibrationRequest(joint=joint, run_ids=list(runs), activate=activate, force=force)
    if isinstance(holdout, bool):
        raise invalid("holdout: a fraction between 0 and 1, or a list of run ids")
    if isinstance(holdout, (int, float)):
        if not 0 < holdout < 1:
            raise invalid(f"holdout fraction {holdout}: between 0 and 1, or a list of run ids")
        req.holdout_fraction = float(holdout)
    elif holdout is not None:
        req.holdout_run_ids.extend(list(holdout))
    return req


def capture_request(
    joint: str,
    duration_s: float,
    verify_s: float | None,
    payloads_kg: Sequence[float],
    hold_s: float | None,
    dp_max_pa: float | None,
    seed: int,
    activate: bool,
    force: bool,
) -> calibration_pb2.CaptureCalibrationRequest:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise invalid(f"duration_s {duration_s}: above 0")
    req = calibration_pb2.CaptureCalibrationRequest(
        joint=joint,
        duration=to_duration(duration_s),
        payloads_kg=list(payloads_kg),
        dp_max_pa=dp_max_pa or 0.0,
        seed=seed,
        activate=activate,
        force=force,
    )
    if verify_s is not None:
        req.verify_duration.CopyFrom(to_duration(verify_s))
    if hold_s is not None:
        req.hold.CopyFrom(to_duration(hold_s))
    return req


def open_request(
    joint: str, feedback: str, label: str, u_rad: float | None, v_rad: float | None
) -> control_pb2.ControlRequest:
    if feedback not in _FEEDBACK:
        raise invalid(f"feedback {feedback!r}: one of {sorted(_FEEDBACK)}")
    o = control_pb2.OpenSession(joint=joint, feedback=_FEEDBACK[feedback], label=label)
    if u_rad is not None or v_rad is not None:
        o.setpoint.CopyFrom(control_pb2.Setpoint(u_rad=u_rad or 0.0, v_rad=v_rad or 0.0))
    return control_pb2.ControlRequest(open=o)


def setpoint(
    u_deg: float | None, v_deg: float | None, u_rad: float | None, v_rad: float | None
) -> control_pb2.ControlRequest:
    """A setpoint in degrees or radians (not both for one axis)."""
    if (u_deg is not None and u_rad is not None) or (v_deg is not None and v_rad is not None):
        raise invalid("give each axis in degrees or in radians, not both")
    u = math.radians(u_deg) if u_deg is not None else (u_rad or 0.0)
    v = math.radians(v_deg) if v_deg is not None else (v_rad or 0.0)
    if not (math.isfinite(u) and math.isfinite(v)):
        raise invalid(f"setpoint ({u}, {v}) rad is not finite")
    return control_pb2.ControlRequest(setpoint=control_pb2.Setpoint(u_rad=u, v_rad=v))


def trajectory(points_deg: Sequence[tuple[float, float, float]]) -> control_pb2.ControlRequest:
    """(t_s, u_deg, v_deg) points, t_s from when the server receives them."""
    t = control_pb2.Trajectory()
    for at, u, v in points_deg:
        t.points.append(
            control_pb2.TrajectoryPoint(
                at=to_duration(at), setpoint=control_pb2.Setpoint(u_rad=math.radians(u), v_rad=math.radians(v))
            )
        )
    return control_pb2.ControlRequest(trajectory=t)


HEARTBEAT = control_pb2.ControlRequest(heartbeat=control_pb2.Heartbeat())
FINISH = control_pb2.ControlRequest(finish=control_pb2.Finish())


def channel_credentials(pem: bytes | None) -> grpc.ChannelCredentials:
    return grpc.ssl_channel_credentials(root_certificates=pem)
