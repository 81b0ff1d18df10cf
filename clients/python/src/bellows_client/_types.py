"""The values the API returns, as plain dataclasses in SI units.

Field names follow bellows.v1, units in their names (``u_rad``,
``pressure_pa``); times are timezone-aware UTC datetimes. Every type has
``to_dict()``, which gives plain Python values (for JSON, pandas, logging).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from typing import Any

from google.protobuf import duration_pb2, timestamp_pb2

from ._proto.bellows.v1 import calibration_pb2, control_pb2, joint_pb2, runs_pb2

_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


def to_datetime(t: timestamp_pb2.Timestamp) -> datetime:
    """A protobuf Timestamp as an aware UTC datetime (microseconds)."""
    return _EPOCH + timedelta(seconds=t.seconds, microseconds=t.nanos // 1000)


def maybe_datetime(msg: Any, name: str) -> datetime | None:
    return to_datetime(getattr(msg, name)) if msg.HasField(name) else None


def to_timestamp(t: datetime) -> timestamp_pb2.Timestamp:
    """An aware datetime (a naive one is taken as UTC) as a Timestamp."""
    if t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    us = (t - _EPOCH) // timedelta(microseconds=1)
    return timestamp_pb2.Timestamp(seconds=us // 1_000_000, nanos=(us % 1_000_000) * 1000)


def to_duration(seconds: float) -> duration_pb2.Duration:
    d = duration_pb2.Duration()
    d.FromNanoseconds(round(seconds * 1e9))
    return d


class _Dict:
    def to_dict(self) -> dict[str, Any]:
        """The fields as plain values (nested dataclasses become dicts)."""
        return dataclasses.asdict(self)  # type: ignore[call-overload, no-any-return]


@dataclass(frozen=True, slots=True)
class Bend(_Dict):
    """One constant-curvature section (Eq. 1): rotation vector (u, v), and θ, φ."""

    u_rad: float
    v_rad: float
    theta_rad: float
    phi_rad: float

    @property
    def u_deg(self) -> float:
        return math.degrees(self.u_rad)

    @property
    def v_deg(self) -> float:
        return math.degrees(self.v_rad)

    @staticmethod
    def of(b: joint_pb2.Bend) -> Bend:
        return Bend(b.u_rad, b.v_rad, b.theta_rad, b.phi_rad)


@dataclass(frozen=True, slots=True)
class Quality(_Dict):
    """What may be wrong with a pose: ``ok`` when nothing is, ``valid`` when it may be used."""

    ok: bool
    valid: bool
    invalid_reasons: list[str]
    channel_flags: list[list[str]]
    outside_calibrated_range: bool
    model_default_calibration: bool
    held: bool

    @staticmethod
    def of(q: joint_pb2.PoseQuality) -> Quality:
        return Quality(
            ok=q.ok,
            valid=q.valid,
            invalid_reasons=list(q.invalid_reasons),
            channel_flags=[list(c.flags) for c in q.channel_flags],
            outside_calibrated_range=q.outside_calibrated_range,
            model_default_calibration=q.model_default_calibration,
            held=q.held,
        )


def _vec(v: joint_pb2.Vector3) -> tuple[float, float, float]:
    return (v.x, v.y, v.z)


@dataclass(frozen=True, slots=True)
class Pose(_Dict):
    """One pose estimate (bellows.v1.Pose)."""

    sequence: int
    epoch: int
    acquired_time: datetime
    host_time: datetime
    inductance_h: list[float]
    proximal: Bend
    distal: Bend
    overall: Bend
    twist_rad: float
    orientation_xyzw: tuple[float, float, float, float]
    tip_position_m: tuple[float, float, float]
    lateral_displacement_x_m: float
    lateral_displacement_y_m: float
    arm_tip_position_m: tuple[float, float, float] | None
    calibration: int
    quality: Quality
    imu: Bend | None
    missed: int = 0
    """Poses this subscriber missed just before this one (streams only)."""

    @staticmethod
    def of(p: joint_pb2.Pose, missed: int = 0) -> Pose:
        o = p.orientation
        return Pose(
            sequence=p.sequence,
            epoch=p.epoch,
            acquired_time=to_datetime(p.acquired_time),
            host_time=to_datetime(p.host_time),
            inductance_h=list(p.inductance_h),
            proximal=Bend.of(p.proximal),
            distal=Bend.of(p.distal),
            overall=Bend.of(p.overall),
            twist_rad=p.twist_rad,
            orientation_xyzw=(o.x, o.y, o.z, o.w),
            tip_position_m=_vec(p.tip_position_m),
            lateral_displacement_x_m=p.lateral_displacement_x_m,
            lateral_displacement_y_m=p.lateral_displacement_y_m,
            arm_tip_position_m=_vec(p.arm_tip_position_m) if p.HasField("arm_tip_position_m") else None,
            calibration=p.calibration,
            quality=Quality.of(p.quality),
            imu=Bend.of(p.imu) if p.HasField("imu") else None,
            missed=missed,
        )


@dataclass(frozen=True, slots=True)
class Gap(_Dict):
    """Sequence numbers this subscriber will never receive, and why
    ("device reconnected", "not in the in-memory ring", "server restarted").
    ``last_sequence`` is 2**64-1 when the end is unknown (a new epoch)."""

    first_sequence: int
    last_sequence: int
    reason: str


@dataclass(frozen=True, slots=True)
class RawChannel(_Dict):
    """One LDC1614 channel of one sample."""

    raw: int
    code: int
    frequency_hz: float | None
    inductance_h: float | None
    flags: list[str]
    rejected: bool


@dataclass(frozen=True, slots=True)
class RawSample(_Dict):
    """One raw sample (bellows.v1.StreamRawResponse)."""

    sequence: int
    epoch: int
    bridge_sequence: int
    acquired_time: datetime
    status: int
    channels: list[RawChannel]
    missed: int

    @staticmethod
    def of(r: joint_pb2.StreamRawResponse) -> RawSample:
        return RawSample(
            sequence=r.sequence,
            epoch=r.epoch,
            bridge_sequence=r.bridge_sequence,
            acquired_time=to_datetime(r.acquired_time),
            status=r.status,
            channels=[
                RawChannel(
                    raw=c.raw,
                    code=c.code,
                    frequency_hz=c.frequency_hz if c.HasField("frequency_hz") else None,
                    inductance_h=c.inductance_h if c.HasField("inductance_h") else None,
                    flags=list(c.flags),
                    rejected=c.rejected,
                )
                for c in r.channels
            ],
            missed=r.missed,
        )


def _enum(enum: Any, value: int, prefix: str) -> str:
    """An enum value's name without its prefix: ``CONNECTED`` for DEVICE_STATE_CONNECTED."""
    try:
        return str(enum.Name(value)).removeprefix(prefix)
    except ValueError:
        return str(value)


@dataclass(frozen=True, slots=True)
class Joint(_Dict):
    """A joint the server owns, and its state."""

    name: str
    #: "connecting", "connected", "reconnecting", "failed" or "stopped", as the Rust client spells it.
    device_state: str
    device_state_reason: str
    bridge_firmware: str
    device_path: str
    active_calibration: int
    calibration_is_model_default: bool
    epoch: int
    last_sequence: int
    control_holder: str
    commanded_pressure_pa: list[float]
    measured_pressure_pa: list[float]
    counters: dict[str, int]
    bridge: dict[str, int | float | bool | str]

    @staticmethod
    def of(j: joint_pb2.Joint) -> Joint:
        c = j.counters
        return Joint(
            name=j.name,
            device_state=_enum(joint_pb2.DeviceState, j.device_state, "DEVICE_STATE_").lower(),
            device_state_reason=j.device_state_reason,
            bridge_firmware=j.bridge_firmware,
            device_path=j.device_path,
            active_calibration=j.active_calibration,
            calibration_is_model_default=j.calibration_is_model_default,
            epoch=j.epoch,
            last_sequence=j.last_sequence,
            control_holder=j.control_holder,
            commanded_pressure_pa=list(j.commanded_pressure_pa),
            measured_pressure_pa=list(j.measured_pressure_pa),
            counters={f.name: int(getattr(c, f.name)) for f in c.DESCRIPTOR.fields},
            bridge={
                "boots": int(j.bridge.boots),
                "firmware_boot_count": int(j.bridge.firmware_boot_count),
                "reset_cause": j.bridge.reset_cause,
                "int0_edges": int(j.bridge.int0_edges),
                "sets_read": int(j.bridge.sets_read),
                "intb_low": bool(j.bridge.intb_low),
                "register_read_us": float(j.bridge.register_read_us),
                "edge_to_last_read_max_us": float(j.bridge.edge_to_last_read_max_us),
            },
        )


@dataclass(frozen=True, slots=True)
class Run(_Dict):
    """A run and its summary."""

    run_id: int
    joint: str
    label: str
    notes: str
    started_by: str
    start_time: datetime | None
    end_time: datetime | None
    state: str
    calibrations: list[int]
    config_snapshot: dict[str, Any]
    sample_count: int
    samples_lost: int
    writer_lost: int
    duration_s: float
    has_error_summary: bool
    rms_imu_error_deg: float | None
    imu_samples: int
    rms_tracking_error_deg: float | None
    controlled_samples: int

    @staticmethod
    def of(r: runs_pb2.Run) -> Run:
        try:
            snapshot = json.loads(r.config_snapshot_json) if r.config_snapshot_json else {}
        except ValueError:
            snapshot = {}
        return Run(
            run_id=r.run_id,
            joint=r.joint,
            label=r.label,
            notes=r.notes,
            started_by=r.started_by,
            start_time=maybe_datetime(r, "start_time"),
            end_time=maybe_datetime(r, "end_time"),
            state=_enum(runs_pb2.RunState, r.state, "RUN_STATE_"),
            calibrations=list(r.calibrations),
            config_snapshot=snapshot if isinstance(snapshot, dict) else {},
            sample_count=r.sample_count,
            samples_lost=r.samples_lost,
            writer_lost=r.writer_lost,
            duration_s=r.duration_s,
            has_error_summary=r.has_error_summary,
            rms_imu_error_deg=r.rms_imu_error_deg if r.HasField("rms_imu_error_deg") else None,
            imu_samples=r.imu_samples,
            rms_tracking_error_deg=r.rms_tracking_error_deg if r.HasField("rms_tracking_error_deg") else None,
            controlled_samples=r.controlled_samples,
        )


@dataclass(frozen=True, slots=True)
class RunEvent(_Dict):
    """Something that happened during a run ("reconnect", "setpoint", …)."""

    time: datetime
    kind: str
    detail: str

    @staticmethod
    def of(e: runs_pb2.RunEvent) -> RunEvent:
        return RunEvent(to_datetime(e.time), e.kind, e.detail)


@dataclass(frozen=True, slots=True)
class ReEstimate(_Dict):
    """A run's estimates recomputed under another calibration, compared with those recorded."""

    run_id: int
    calibration_version: int
    recorded_calibrations: list[int]
    samples: int
    rms_difference_deg: float
    rms_bend_difference_rad: list[float]
    rms_tip_difference_m: float
    imu_samples: int
    recorded_rms_imu_error_deg: float | None
    reestimated_rms_imu_error_deg: float | None
    outside_range_samples: int

    @staticmethod
    def of(r: runs_pb2.ReEstimateResponse) -> ReEstimate:
        return ReEstimate(
            run_id=r.run_id,
            calibration_version=r.calibration_version,
            recorded_calibrations=list(r.recorded_calibrations),
            samples=r.samples,
            rms_difference_deg=r.rms_difference_deg,
            rms_bend_difference_rad=list(r.rms_bend_difference_rad),
            rms_tip_difference_m=r.rms_tip_difference_m,
            imu_samples=r.imu_samples,
            recorded_rms_imu_error_deg=r.recorded_rms_imu_error_deg
            if r.HasField("recorded_rms_imu_error_deg")
            else None,
            reestimated_rms_imu_error_deg=(
                r.reestimated_rms_imu_error_deg if r.HasField("reestimated_rms_imu_error_deg") else None
            ),
            outside_range_samples=r.outside_range_samples,
        )


@dataclass(frozen=True, slots=True)
class ExportSummary(_Dict):
    """What an export wrote."""

    path: str
    format: str
    samples: int
    bytes: int
    messages_per_topic: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class CalibrationInfo(_Dict):
    """A stored calibration version, without its polynomials."""

    joint: str
    version: int
    content_hash: str
    create_time: datetime | None
    author: str
    method: str
    source_runs: list[int]
    holdout_runs: list[int]
    active: bool
    holdout_orientation_rmse_deg: float | None
    inductance_min_h: list[float]
    inductance_max_h: list[float]
    # Provenance ids that are not runs of this joint on this server: kept as
    # history, they keep nothing from deletion or retention.
    foreign_runs: list[int]
    # The holdout RMSE this server computed itself, degrees; None: unverified
    # (holdout_orientation_rmse_deg is the document's claim, activation needs force).
    verified_holdout_rmse_deg: float | None

    @staticmethod
    def of(i: calibration_pb2.CalibrationInfo) -> CalibrationInfo:
        return CalibrationInfo(
            joint=i.joint,
            version=i.version,
            content_hash=i.content_hash,
            create_time=maybe_datetime(i, "create_time"),
            author=i.author,
            method=i.method,
            source_runs=list(i.source_runs),
            holdout_runs=list(i.holdout_runs),
            active=i.active,
            holdout_orientation_rmse_deg=(
                i.holdout_orientation_rmse_deg if i.HasField("holdout_orientation_rmse_deg") else None
            ),
            inductance_min_h=list(i.inductance_min_h),
            inductance_max_h=list(i.inductance_max_h),
            foreign_runs=list(i.foreign_runs),
            verified_holdout_rmse_deg=(
                i.verified_holdout_rmse_deg if i.HasField("verified_holdout_rmse_deg") else None
            ),
        )


@dataclass(frozen=True, slots=True)
class Calibration(_Dict):
    """A stored version with its document (docs/calibration.md)."""

    info: CalibrationInfo
    document: dict[str, Any]


@dataclass(frozen=True, slots=True)
class FitReport(_Dict):
    """Table III's comparison on the same data."""

    fit_samples: int
    holdout_samples: int
    two_variable_rmse_deg: float
    two_variable_degree3_rmse_deg: float
    one_variable_rmse_deg: float
    fit_rmse_rad: list[float]
    fit_r2: list[float]

    @staticmethod
    def of(r: calibration_pb2.FitReport) -> FitReport:
        return FitReport(
            r.fit_samples,
            r.holdout_samples,
            r.two_variable_rmse_deg,
            r.two_variable_degree3_rmse_deg,
            r.one_variable_rmse_deg,
            list(r.fit_rmse_rad),
            list(r.fit_r2),
        )


@dataclass(frozen=True, slots=True)
class FitResult(_Dict):
    """A fitted version, its report, and (for a capture) the run that recorded it."""

    info: CalibrationInfo
    report: FitReport
    run_id: int | None = None


@dataclass(frozen=True, slots=True)
class CaptureProgress(_Dict):
    """How far a capture is: ``fraction`` from 0 to 1 over the whole procedure."""

    phase: str
    fraction: float
    samples: int
    payload_kg: float
    dp2_pa: float
    dp3_pa: float

    @staticmethod
    def of(p: calibration_pb2.CaptureProgress) -> CaptureProgress:
        return CaptureProgress(p.phase, p.fraction, p.samples, p.payload_kg, p.dp2_pa, p.dp3_pa)


@dataclass(frozen=True, slots=True)
class Tick(_Dict):
    """The controller at one tick of a control session."""

    tick: int
    time: datetime
    sample_sequence: int
    setpoint_u_rad: float
    setpoint_v_rad: float
    estimate_u_rad: float
    estimate_v_rad: float
    error_u_rad: float
    error_v_rad: float
    dp2_pa: float
    dp3_pa: float
    pressures_pa: list[float]
    saturated_u: bool
    saturated_v: bool
    held: bool
    flags: list[str]
    sample_to_command_us: float
    jitter_us: float
    measured_pressure_pa: list[float]

    @staticmethod
    def of(t: control_pb2.ControllerTick) -> Tick:
        return Tick(
            tick=t.tick,
            time=to_datetime(t.time),
            sample_sequence=t.sample_sequence,
            setpoint_u_rad=t.setpoint.u_rad,
            setpoint_v_rad=t.setpoint.v_rad,
            estimate_u_rad=t.estimate.u_rad,
            estimate_v_rad=t.estimate.v_rad,
            error_u_rad=t.error_u_rad,
            error_v_rad=t.error_v_rad,
            dp2_pa=t.dp2_pa,
            dp3_pa=t.dp3_pa,
            pressures_pa=list(t.pressures_pa),
            saturated_u=t.saturated_u,
            saturated_v=t.saturated_v,
            held=t.held,
            flags=[_enum(control_pb2.ControlFlag, f, "CONTROL_FLAG_") for f in t.flags],
            sample_to_command_us=t.sample_to_command_us,
            jitter_us=t.jitter_us,
            measured_pressure_pa=list(t.measured_pressure_pa),
        )


@dataclass(frozen=True, slots=True)
class SafeState(_Dict):
    """How a session ended (or what Stop did), and the safe state the bridge acknowledged."""

    reason: str
    detail: str
    safe_pressures_pa: list[float]
    safe_state_acknowledged: bool
    safe_state_detail: str
    session_ended: bool = True

    @staticmethod
    def of_ended(e: control_pb2.SessionEnded) -> SafeState:
        return SafeState(
            reason=_enum(control_pb2.SessionEndReason, e.reason, "SESSION_END_REASON_"),
            detail=e.detail,
            safe_pressures_pa=list(e.safe_pressures_pa),
            safe_state_acknowledged=e.safe_state_acknowledged,
            safe_state_detail=e.safe_state_detail,
        )

    @staticmethod
    def of_stop(s: control_pb2.StopResponse) -> SafeState:
        return SafeState(
            reason="STOPPED",
            detail="",
            safe_pressures_pa=list(s.safe_pressures_pa),
            safe_state_acknowledged=s.safe_state_acknowledged,
            safe_state_detail=s.safe_state_detail,
            session_ended=s.session_ended,
        )
