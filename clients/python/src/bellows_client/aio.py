"""The asyncio client: the same names as ``bellows_client.Client``, awaited.

async with bellows_client.aio.Client() as c:
    async for item in c.stream_poses("joint0"):
        ...
"""

from __future__ import annotations

import asyncio
import builtins
import contextlib
import math
import os
from collections.abc import AsyncIterator, Callable, Sequence
from datetime import datetime
from types import TracebackType
from typing import TYPE_CHECKING, Any, TypeVar

import grpc
import grpc.aio
from google.protobuf import json_format

from . import _calls as calls
from ._address import CHANNEL_OPTIONS, metadata, resolve
from ._columns import Accumulator
from ._errors import BellowsError, FailedPrecondition, Unavailable, from_rpc
from ._proto.bellows.v1 import (
    calibration_pb2,
    calibration_pb2_grpc,
    control_pb2,
    control_pb2_grpc,
    joint_pb2,
    joint_pb2_grpc,
    runs_pb2,
    runs_pb2_grpc,
)
from ._types import (
    Calibration,
    CalibrationInfo,
    CaptureProgress,
    ExportSummary,
    FitReport,
    FitResult,
    Gap,
    Joint,
    Pose,
    RawSample,
    ReEstimate,
    Run,
    RunEvent,
    SafeState,
    Tick,
)
from .client import _indexed, _parquet, _require_pandas

__all__ = ["Client", "ControlSession"]

if TYPE_CHECKING:
    import numpy.typing as npt
    import pandas as pd

T = TypeVar("T")


class Client:
    """A connection to a bellows server, for asyncio (see ``bellows_client.Client``)."""

    def __init__(
        self,
        address: str | None = None,
        *,
        token: str | None = None,
        tls_ca: str | os.PathLike[str] | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        self._target = resolve(address, token, tls_ca)
        self.address = self._target.host_port
        self.timeout_s = timeout_s
        self._metadata = metadata(self._target)
        if self._target.tls:
            creds = calls.channel_credentials(self._target.tls_ca_pem)
            self._channel = grpc.aio.secure_channel(self.address, creds, options=CHANNEL_OPTIONS)
        else:
            self._channel = grpc.aio.insecure_channel(self.address, options=CHANNEL_OPTIONS)
        self._joints = joint_pb2_grpc.JointServiceStub(self._channel)
        self._runs = runs_pb2_grpc.RunServiceStub(self._channel)
        self._cal = calibration_pb2_grpc.CalibrationServiceStub(self._channel)
        self._control = control_pb2_grpc.ControlServiceStub(self._channel)
        self.runs = Runs(self)
        self.calibrations = Calibrations(self)
        self.control = Control(self)

    async def __aenter__(self) -> Client:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._channel.close(grace=None)

    async def _unary(self, method: Any, request: Any, timeout_s: float | None = None) -> Any:
        try:
            return await method(request, timeout=timeout_s or self.timeout_s, metadata=self._metadata)
        except grpc.RpcError as e:
            raise from_rpc(e) from None

    async def _stream(self, method: Any, request: Any) -> AsyncIterator[Any]:
        call = method(request, metadata=self._metadata)
        try:
            async for m in call:
                yield m
        except grpc.RpcError as e:
            raise from_rpc(e) from None
        finally:
            call.cancel()

    async def joints(self, *, timeout: float | None = None) -> list[Joint]:
        r = await self._unary(self._joints.ListJoints, joint_pb2.ListJointsRequest(), timeout_s=timeout)
        return [Joint.of(j) for j in r.joints]

    async def joint(self, joint: str = "joint0", *, timeout: float | None = None) -> Joint:
        return Joint.of(
            (await self._unary(self._joints.GetJoint, joint_pb2.GetJointRequest(joint=joint), timeout_s=timeout)).joint
        )

    async def pose(self, joint: str = "joint0", *, timeout: float | None = None) -> Pose:
        return Pose.of(
            (await self._unary(self._joints.GetPose, joint_pb2.GetPoseRequest(joint=joint), timeout_s=timeout)).pose
        )

    async def stream_poses(
        self,
        joint: str = "joint0",
        *,
        max_rate_hz: float | None = None,
        policy: str = "latest",
        queue_depth: int = 0,
        resume: bool = True,
        patience_s: float = 30.0,
    ) -> AsyncIterator[Pose | Gap]:
        state = calls.PoseResume(resume)
        follow = calls.Follow("pose", self.address, patience_s, reconnects=True)

        def request() -> joint_pb2.StreamPoseRequest:
            return calls.stream_pose_request(joint, max_rate_hz, policy, queue_depth, state.point())

        async for item in self._follow(self._joints.StreamPose, request, state.items, follow):
            yield item

    async def stream_raw(
        self, joint: str = "joint0", *, decimation: int = 1, resume: bool = True, patience_s: float = 30.0
    ) -> AsyncIterator[RawSample | Gap]:
        state = calls.RawResume(decimation, joint)
        follow = calls.Follow("raw", self.address, patience_s, reconnects=resume)
        async for item in self._follow(self._joints.StreamRaw, state.request, state.items, follow):
            yield item

    async def _follow(
        self, method: Any, request: Callable[[], Any], items: Callable[[Any], list[T]], follow: calls.Follow
    ) -> AsyncIterator[T]:
        """A server stream opened again after it ends or breaks, as ``follow`` says."""
        while True:
            error = None
            try:
                async for m in self._stream(method, request()):
                    for item in items(m):
                        yield item
                    follow.progressed()
            except BellowsError as e:
                error = e
            delay = follow.after(error)
            if delay is None:
                return
            await asyncio.sleep(delay)


class Runs:
    def __init__(self, c: Client) -> None:
        self._c = c

    async def start(
        self, joint: str = "joint0", label: str = "", notes: str = "", *, timeout: float | None = None
    ) -> int:
        req = runs_pb2.StartRunRequest(joint=joint, label=label, notes=notes)
        return int((await self._c._unary(self._c._runs.StartRun, req, timeout_s=timeout)).run.run_id)

    async def stop(self, run_id: int, *, timeout: float | None = None) -> Run:
        return Run.of(
            (await self._c._unary(self._c._runs.StopRun, runs_pb2.StopRunRequest(run_id=run_id), timeout_s=timeout)).run
        )

    async def list(
        self,
        *,
        joint: str | None = None,
        label: str | None = None,
        state: str | None = None,
        start_after: datetime | None = None,
        start_before: datetime | None = None,
        timeout: float | None = None,
    ) -> builtins.list[Run]:
        out: builtins.list[Run] = []
        token = ""
        while True:
            req = calls.list_request(joint, label, state, start_after, start_before, token)
            r = await self._c._unary(self._c._runs.ListRuns, req, timeout_s=timeout)
            out += [Run.of(x) for x in r.runs]
            token = r.next_page_token
            if not token:
                return out

    async def get(self, run_id: int, *, timeout: float | None = None) -> Run:
        return Run.of(
            (await self._c._unary(self._c._runs.GetRun, runs_pb2.GetRunRequest(run_id=run_id), timeout_s=timeout)).run
        )

    async def events(self, run_id: int, *, timeout: float | None = None) -> builtins.list[RunEvent]:
        r = await self._c._unary(self._c._runs.GetRun, runs_pb2.GetRunRequest(run_id=run_id), timeout_s=timeout)
        return [RunEvent.of(e) for e in r.events]

    async def _accumulate(
        self, run_id: int, *, start: datetime | None = None, end: datetime | None = None, every: int = 1
    ) -> Accumulator:
        req = calls.read_request(run_id, start, end, every)
        acc = Accumulator()
        async for m in self._c._stream(self._c._runs.ReadRun, req):
            if not m.HasField("columns"):
                raise BellowsError(
                    "the server sent rows to a columnar read: is it older than this client?", "UNIMPLEMENTED"
                )
            acc.add(m.columns)
        return acc

    async def read(
        self,
        run_id: int,
        *,
        start: datetime | None = None,
        end: datetime | None = None,
        every: int = 1,
        index: str | None = None,
    ) -> pd.DataFrame:
        """The run's samples as a pandas DataFrame (:meth:`bellows_client.Client` ``runs.read``)."""
        _require_pandas()
        acc = await self._accumulate(run_id, start=start, end=end, every=every)
        return _indexed(acc.frame(), index)

    async def read_arrays(
        self,
        run_id: int,
        *,
        start: datetime | None = None,
        end: datetime | None = None,
        every: int = 1,
    ) -> dict[str, npt.NDArray[Any]]:
        """The same columns as :meth:`read`, as numpy arrays, without pandas."""
        return (await self._accumulate(run_id, start=start, end=end, every=every)).arrays()

    async def delete(self, run_id: int, force: bool = False, *, timeout: float | None = None) -> None:
        await self._c._unary(
            self._c._runs.DeleteRun, runs_pb2.DeleteRunRequest(run_id=run_id, force=force), timeout_s=timeout
        )

    async def export(
        self, run_id: int, path: str | os.PathLike[str], format: str = "mcap", *, scene_hz: float | None = None
    ) -> ExportSummary:
        fmt = calls.export_format(format)
        final, tmp = calls.partial(path)
        try:
            if fmt == "mcap":
                req = runs_pb2.ExportRunRequest(
                    run_id=run_id, format=runs_pb2.EXPORT_FORMAT_MCAP, scene_hz=scene_hz or 0.0
                )
                summary: runs_pb2.ExportSummary | None = None
                with open(tmp, "wb") as f:
                    async for m in self._c._stream(self._c._runs.ExportRun, req):
                        f.write(m.data)
                        if m.HasField("summary"):
                            summary = m.summary
                if summary is None:
                    raise BellowsError("the export ended without its summary", "DATA_LOSS")
                os.replace(tmp, final)
                return ExportSummary(str(final), fmt, summary.samples, summary.bytes, dict(summary.messages_per_topic))
            frame = (await self._accumulate(run_id)).frame()
            if fmt == "csv":
                frame.to_csv(tmp, index=False)
            else:
                _parquet(frame, tmp)
            os.replace(tmp, final)
            return ExportSummary(str(final), fmt, len(frame), final.stat().st_size)
        finally:
            tmp.unlink(missing_ok=True)

    async def reestimate(self, run_id: int, calibration: int, *, timeout: float | None = None) -> ReEstimate:
        req = runs_pb2.ReEstimateRequest(run_id=run_id, calibration_version=calibration)
        return ReEstimate.of(await self._c._unary(self._c._runs.ReEstimate, req, timeout_s=timeout or 600))


class Calibrations:
    def __init__(self, c: Client) -> None:
        self._c = c

    async def list(self, joint: str = "joint0", *, timeout: float | None = None) -> builtins.list[CalibrationInfo]:
        r = await self._c._unary(
            self._c._cal.ListCalibrations, calibration_pb2.ListCalibrationsRequest(joint=joint), timeout_s=timeout
        )
        return [CalibrationInfo.of(i) for i in r.calibrations]

    async def active(self, joint: str = "joint0", *, timeout: float | None = None) -> int:
        r = await self._c._unary(
            self._c._cal.ListCalibrations, calibration_pb2.ListCalibrationsRequest(joint=joint), timeout_s=timeout
        )
        return int(r.active_version)

    async def get(self, version: int, joint: str = "joint0", *, timeout: float | None = None) -> Calibration:
        req = calibration_pb2.GetCalibrationRequest(joint=joint, version=version)
        r = await self._c._unary(self._c._cal.GetCalibration, req, timeout_s=timeout)
        return Calibration(CalibrationInfo.of(r.info), calls.parse_document(r.document_json))

    async def upload(
        self,
        doc_or_path: calls.Document,
        activate: bool = False,
        *,
        force: bool = False,
        joint: str = "joint0",
        timeout: float | None = None,
    ) -> CalibrationInfo:
        req = calibration_pb2.UploadCalibrationRequest(joint=joint, document_json=calls.document_json(doc_or_path))
        info = CalibrationInfo.of((await self._c._unary(self._c._cal.UploadCalibration, req, timeout_s=timeout)).info)
        return await self.activate(info.version, force=force, joint=joint) if activate else info

    async def activate(
        self, version: int, force: bool = False, *, joint: str = "joint0", timeout: float | None = None
    ) -> CalibrationInfo:
        req = calibration_pb2.ActivateCalibrationRequest(joint=joint, version=version, force=force)
        return CalibrationInfo.of((await self._c._unary(self._c._cal.ActivateCalibration, req, timeout_s=timeout)).info)

    async def rollback(self, joint: str = "joint0", *, timeout: float | None = None) -> int:
        req = calibration_pb2.RollbackCalibrationRequest(joint=joint)
        return int((await self._c._unary(self._c._cal.RollbackCalibration, req, timeout_s=timeout)).active_version)

    async def export(
        self,
        version: int,
        path: str | os.PathLike[str] | None = None,
        *,
        joint: str = "joint0",
        timeout: float | None = None,
    ) -> dict[str, Any]:
        req = calibration_pb2.ExportCalibrationRequest(joint=joint, version=version)
        text = (await self._c._unary(self._c._cal.ExportCalibration, req, timeout_s=timeout)).document_json
        if path is not None:
            with open(path, "w") as f:
                f.write(text)
        return calls.parse_document(text)

    async def fit(
        self,
        runs: Sequence[int],
        holdout: Sequence[int] | float | None = None,
        *,
        activate: bool = False,
        force: bool = False,
        joint: str = "joint0",
        timeout: float | None = None,
    ) -> FitResult:
        req = calls.fit_request(joint, runs, holdout, activate, force)
        r = await self._c._unary(self._c._cal.FitCalibration, req, timeout_s=timeout or 600)
        return FitResult(CalibrationInfo.of(r.info), FitReport.of(r.report))

    async def capture(
        self,
        duration_s: float,
        *,
        verify_s: float | None = None,
        payloads_kg: Sequence[float] = (),
        hold_s: float | None = None,
        dp_max_pa: float | None = None,
        seed: int = 0,
        activate: bool = False,
        force: bool = False,
        joint: str = "joint0",
        progress: Callable[[CaptureProgress], None] | None = None,
    ) -> FitResult:
        req = calls.capture_request(joint, duration_s, verify_s, payloads_kg, hold_s, dp_max_pa, seed, activate, force)
        async for m in self._c._stream(self._c._cal.CaptureCalibration, req):
            if m.HasField("progress") and progress is not None:
                progress(CaptureProgress.of(m.progress))
            elif m.HasField("result"):
                r = m.result
                return FitResult(CalibrationInfo.of(r.info), FitReport.of(r.report), r.run_id)
        raise BellowsError("the capture ended without a result", "ABORTED")


class Control:
    def __init__(self, c: Client) -> None:
        self._c = c

    def session(
        self,
        joint: str = "joint0",
        feedback: str = "inductance",
        *,
        label: str = "",
        u_deg: float | None = None,
        v_deg: float | None = None,
        heartbeat_s: float = 0.05,
    ) -> ControlSession:
        """``async with client.control.session(...) as s:``, as the sync one."""
        u = None if u_deg is None else math.radians(u_deg)
        v = None if v_deg is None else math.radians(v_deg)
        return ControlSession(self._c, calls.open_request(joint, feedback, label, u, v), heartbeat_s)

    async def stop(self, joint: str = "joint0", *, timeout: float | None = None) -> SafeState:
        return SafeState.of_stop(
            await self._c._unary(self._c._control.Stop, control_pb2.StopRequest(joint=joint), timeout_s=timeout)
        )

    async def set_pressures(
        self, pressures_pa: Sequence[float], joint: str = "joint0", *, timeout: float | None = None
    ) -> list[float]:
        req = control_pb2.SetPressuresRequest(joint=joint, pressures_pa=list(pressures_pa))
        return list((await self._c._unary(self._c._control.SetPressures, req, timeout_s=timeout)).pressures_pa)

    async def config(self, joint: str = "joint0", *, timeout: float | None = None) -> dict[str, Any]:
        req = control_pb2.GetControllerConfigRequest(joint=joint)
        r = await self._c._unary(self._c._control.GetControllerConfig, req, timeout_s=timeout)
        return json_format.MessageToDict(r.config, preserving_proto_field_name=True)


class ControlSession:
    """An open control session, for asyncio (see ``bellows_client.client.ControlSession``)."""

    def __init__(self, c: Client, open_req: control_pb2.ControlRequest, heartbeat_s: float) -> None:
        self._c = c
        self._open = open_req
        self._heartbeat_s = heartbeat_s
        self._out: asyncio.Queue[control_pb2.ControlRequest | None] = asyncio.Queue()
        self._opened = asyncio.Event()
        self._done = asyncio.Event()
        self.joint = open_req.open.joint
        self.run_id: int | None = None
        self.config: dict[str, Any] = {}
        self.last_tick: Tick | None = None
        self.ticks = 0
        self.ended: SafeState | None = None
        self.error: BellowsError | None = None
        self._call: Any = None
        self._tasks: list[asyncio.Task[None]] = []

    async def _requests(self) -> AsyncIterator[control_pb2.ControlRequest]:
        while (m := await self._out.get()) is not None:
            yield m

    async def _read(self) -> None:
        try:
            async for r in self._call:
                which = r.WhichOneof("event")
                if which == "opened":
                    self.run_id = r.opened.run_id
                    self.config = json_format.MessageToDict(r.opened.config, preserving_proto_field_name=True)
                    self._opened.set()
                elif which == "tick":
                    self.last_tick = Tick.of(r.tick)
                    self.ticks += 1
                elif which == "ended":
                    self.ended = SafeState.of_ended(r.ended)
        except grpc.RpcError as e:
            if not (isinstance(e, grpc.aio.AioRpcError) and e.code() == grpc.StatusCode.CANCELLED and self.ended):
                self.error = from_rpc(e)
        except asyncio.CancelledError:
            pass
        finally:
            self._done.set()
            self._opened.set()
            self._out.put_nowait(None)

    async def _beat(self) -> None:
        while not self._done.is_set():
            try:
                await asyncio.wait_for(self._done.wait(), self._heartbeat_s)
            except asyncio.TimeoutError:
                self._out.put_nowait(calls.HEARTBEAT)

    async def __aenter__(self) -> ControlSession:
        self._out.put_nowait(self._open)
        self._call = self._c._control.Control(self._requests(), metadata=self._c._metadata)
        self._tasks.append(asyncio.create_task(self._read()))
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._opened.wait(), self._c.timeout_s)
        if self.run_id is None:
            self._call.cancel()
            raise self.error or Unavailable("the control session did not open", "UNAVAILABLE")
        self._tasks.append(asyncio.create_task(self._beat()))
        return self

    def _send(self, m: control_pb2.ControlRequest) -> None:
        if self._done.is_set():
            why = self.ended.reason if self.ended else (self.error.message if self.error else "closed")
            raise FailedPrecondition(f"the control session has ended ({why})", "FAILED_PRECONDITION")
        self._out.put_nowait(m)

    async def set(
        self,
        u_deg: float | None = None,
        v_deg: float | None = None,
        *,
        u_rad: float | None = None,
        v_rad: float | None = None,
    ) -> None:
        self._send(calls.setpoint(u_deg, v_deg, u_rad, v_rad))

    async def trajectory(self, points_deg: Sequence[tuple[float, float, float]]) -> None:
        self._send(calls.trajectory(points_deg))

    async def close(self, timeout_s: float = 5.0) -> SafeState | None:
        if not self._done.is_set():
            self._out.put_nowait(calls.FINISH)
            try:
                await asyncio.wait_for(self._done.wait(), timeout_s)
            except asyncio.TimeoutError:
                # The server ends a session whose client is gone, safe state included.
                self._call.cancel()
                await asyncio.wait_for(self._done.wait(), timeout_s)
        for t in self._tasks:
            t.cancel()
        return self.ended

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # Shielded: a cancelled task still finishes its session before it unwinds.
        await asyncio.shield(self.close())
