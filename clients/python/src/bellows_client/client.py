"""The synchronous client. ``bellows_client.aio`` has the same API for asyncio."""

from __future__ import annotations

import builtins
import os
import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from datetime import datetime
from types import TracebackType
from typing import TYPE_CHECKING, Any, TypeVar

import grpc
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

if TYPE_CHECKING:
    import numpy.typing as npt
    import pandas as pd

T = TypeVar("T")


def _require_pandas() -> None:
    try:
        import pandas  # noqa: F401
    except ImportError:
        raise ImportError(
            "runs.read() returns a pandas DataFrame and needs pandas: pip install 'bellows-client[pandas]' "
            "(runs.read_arrays() gives numpy arrays without it)"
        ) from None


def _indexed(frame: pd.DataFrame, index: str | None) -> pd.DataFrame:
    """``frame`` indexed by one of its columns: ``time`` or ``t_s``, or none."""
    if index is None:
        return frame
    if index not in ("time", "t_s"):
        raise ValueError(f'index must be None, "time" or "t_s", not {index!r}')
    indexed: pd.DataFrame = frame.set_index(index, drop=False)
    return indexed


def _parquet(frame: Any, path: os.PathLike[str]) -> None:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise ImportError("a Parquet export needs pyarrow: pip install 'bellows-client[parquet]'") from None
    frame.to_parquet(path, index=False)


class Client:
    """A connection to a bellows server.

    ``address`` is ``host:port``, ``http://host:port`` or ``https://host:port``
    (default: ``BELLOWS_SERVER``, then 127.0.0.1:50051); ``token`` defaults to
    ``BELLOWS_TOKEN`` and ``tls_ca``, a PEM file, to ``BELLOWS_TLS_CA``.
    ``timeout_s`` bounds each unary call. Use it as a context manager, or
    call ``close()``.
    """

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
            self._channel = grpc.secure_channel(self.address, creds, options=CHANNEL_OPTIONS)
        else:
            self._channel = grpc.insecure_channel(self.address, options=CHANNEL_OPTIONS)
        self._joints = joint_pb2_grpc.JointServiceStub(self._channel)
        self._runs = runs_pb2_grpc.RunServiceStub(self._channel)
        self._cal = calibration_pb2_grpc.CalibrationServiceStub(self._channel)
        self._control = control_pb2_grpc.ControlServiceStub(self._channel)
        self.runs = Runs(self)
        self.calibrations = Calibrations(self)
        self.control = Control(self)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Closes the connection (any open stream ends)."""
        self._channel.close()

    def _unary(self, method: Any, request: Any, timeout_s: float | None = None) -> Any:
        try:
            return method(request, timeout=timeout_s or self.timeout_s, metadata=self._metadata)
        except grpc.RpcError as e:
            raise from_rpc(e) from None

    def _stream(self, method: Any, request: Any) -> Iterator[Any]:
        call = method(request, metadata=self._metadata)
        try:
            yield from call
        except grpc.RpcError as e:
            raise from_rpc(e) from None
        finally:
            # A reader that stops early (a break, an exception) ends the call
            # now, not when the garbage collector gets to it.
            call.cancel()

    # Joints and poses.

    def joints(self, *, timeout: float | None = None) -> list[Joint]:
        """The joints this server owns."""
        r = self._unary(self._joints.ListJoints, joint_pb2.ListJointsRequest(), timeout_s=timeout)
        return [Joint.of(j) for j in r.joints]

    def joint(self, joint: str = "joint0", *, timeout: float | None = None) -> Joint:
        """One joint's device state, calibration and counters."""
        return Joint.of(
            self._unary(self._joints.GetJoint, joint_pb2.GetJointRequest(joint=joint), timeout_s=timeout).joint
        )

    def pose(self, joint: str = "joint0", *, timeout: float | None = None) -> Pose:
        """The latest pose estimate."""
        return Pose.of(self._unary(self._joints.GetPose, joint_pb2.GetPoseRequest(joint=joint), timeout_s=timeout).pose)

    def stream_poses(
        self,
        joint: str = "joint0",
        *,
        max_rate_hz: float | None = None,
        policy: str = "latest",
        queue_depth: int = 0,
        resume: bool = True,
        patience_s: float = 30.0,
    ) -> Iterator[Pose | Gap]:
        """Poses as they are made. ``policy`` is "latest" (a slow reader gets
        the newest pose; ``Pose.missed`` counts the rest) or "queue" (a
        bounded queue of ``queue_depth``). When the stream breaks (a server
        restart, the network) it reconnects with backoff for up to
        ``patience_s`` and, with ``resume``, continues after the last pose it
        yielded; a ``Gap`` stands where poses were lost."""
        state = calls.PoseResume(resume)
        follow = calls.Follow("pose", self.address, patience_s, reconnects=True)

        def request() -> joint_pb2.StreamPoseRequest:
            return calls.stream_pose_request(joint, max_rate_hz, policy, queue_depth, state.point())

        yield from self._follow(self._joints.StreamPose, request, state.items, follow)

    def stream_raw(
        self, joint: str = "joint0", *, decimation: int = 1, resume: bool = True, patience_s: float = 30.0
    ) -> Iterator[RawSample | Gap]:
        """Raw samples (codes, frequencies, inductances, flags) as they are
        read; reconnects as ``stream_poses`` does, with a ``Gap`` for the
        samples lost meanwhile (StreamRaw itself has no resume point).
        Without ``resume`` it ends when the stream does."""
        state = calls.RawResume(decimation, joint)
        follow = calls.Follow("raw", self.address, patience_s, reconnects=resume)
        yield from self._follow(self._joints.StreamRaw, state.request, state.items, follow)

    def _follow(
        self, method: Any, request: Callable[[], Any], items: Callable[[Any], list[T]], follow: calls.Follow
    ) -> Iterator[T]:
        """A server stream opened again after it ends or breaks, as ``follow`` says."""
        while True:
            error = None
            try:
                for m in self._stream(method, request()):
                    yield from items(m)
                    follow.progressed()
            except BellowsError as e:
                error = e
            delay = follow.after(error)
            if delay is None:
                return
            time.sleep(delay)


class Runs:
    """Run logs: ``client.runs``."""

    def __init__(self, c: Client) -> None:
        self._c = c

    def start(self, joint: str = "joint0", label: str = "", notes: str = "", *, timeout: float | None = None) -> int:
        """Starts recording a joint; returns the run id."""
        req = runs_pb2.StartRunRequest(joint=joint, label=label, notes=notes)
        return int(self._c._unary(self._c._runs.StartRun, req, timeout_s=timeout).run.run_id)

    def stop(self, run_id: int, *, timeout: float | None = None) -> Run:
        """Stops a run; returns it as it ended."""
        return Run.of(
            self._c._unary(self._c._runs.StopRun, runs_pb2.StopRunRequest(run_id=run_id), timeout_s=timeout).run
        )

    def list(
        self,
        *,
        joint: str | None = None,
        label: str | None = None,
        state: str | None = None,
        start_after: datetime | None = None,
        start_before: datetime | None = None,
        timeout: float | None = None,
    ) -> builtins.list[Run]:
        """Runs, newest first, every page; ``state`` is "running",
        "completed", "interrupted" or "failed"."""
        out: builtins.list[Run] = []
        token = ""
        while True:
            req = calls.list_request(joint, label, state, start_after, start_before, token)
            r = self._c._unary(self._c._runs.ListRuns, req, timeout_s=timeout)
            out += [Run.of(x) for x in r.runs]
            token = r.next_page_token
            if not token:
                return out

    def get(self, run_id: int, *, timeout: float | None = None) -> Run:
        """One run with its summary (the RMS errors computed if need be)."""
        return Run.of(
            self._c._unary(self._c._runs.GetRun, runs_pb2.GetRunRequest(run_id=run_id), timeout_s=timeout).run
        )

    def events(self, run_id: int, *, timeout: float | None = None) -> builtins.list[RunEvent]:
        """The run's events in time order."""
        r = self._c._unary(self._c._runs.GetRun, runs_pb2.GetRunRequest(run_id=run_id), timeout_s=timeout)
        return [RunEvent.of(e) for e in r.events]

    def _accumulate(
        self, run_id: int, *, start: datetime | None = None, end: datetime | None = None, every: int = 1
    ) -> Accumulator:
        req = calls.read_request(run_id, start, end, every)
        acc = Accumulator()
        for m in self._c._stream(self._c._runs.ReadRun, req):
            if not m.HasField("columns"):
                raise BellowsError(
                    "the server sent rows to a columnar read: is it older than this client?", "UNIMPLEMENTED"
                )
            acc.add(m.columns)
        return acc

    def read(
        self,
        run_id: int,
        *,
        start: datetime | None = None,
        end: datetime | None = None,
        every: int = 1,
        index: str | None = None,
    ) -> pd.DataFrame:
        """The run's samples from ``start`` (inclusive) to ``end``
        (exclusive), every ``every``-th, as a pandas DataFrame whose columns
        are the export's, with the same names, units and dtypes as
        ``pandas.read_parquet`` gives for its Parquet export (docs/runs.md).
        ``index``: ``"time"`` or ``"t_s"`` to index by that column (kept as
        a column too), or None. Needs the ``[pandas]`` extra."""
        _require_pandas()
        acc = self._accumulate(run_id, start=start, end=end, every=every)
        return _indexed(acc.frame(), index)

    def read_arrays(
        self,
        run_id: int,
        *,
        start: datetime | None = None,
        end: datetime | None = None,
        every: int = 1,
    ) -> dict[str, npt.NDArray[Any]]:
        """The same columns as :meth:`read`, as numpy arrays, without pandas."""
        return self._accumulate(run_id, start=start, end=end, every=every).arrays()

    def delete(self, run_id: int, force: bool = False, *, timeout: float | None = None) -> None:
        """Deletes a run (admin); ``force`` even if calibrations were fitted on it."""
        self._c._unary(
            self._c._runs.DeleteRun, runs_pb2.DeleteRunRequest(run_id=run_id, force=force), timeout_s=timeout
        )

    def export(
        self, run_id: int, path: str | os.PathLike[str], format: str = "mcap", *, scene_hz: float | None = None
    ) -> ExportSummary:
        """Writes the run to ``path``: "mcap" (made by the server: the live
        view's channels, docs/foxglove.md), "csv" or "parquet" (the CSV
        export's columns; parquet needs pyarrow). Written to
        ``path.partial`` and renamed when whole."""
        fmt = calls.export_format(format)
        final, tmp = calls.partial(path)
        try:
            if fmt == "mcap":
                req = runs_pb2.ExportRunRequest(
                    run_id=run_id, format=runs_pb2.EXPORT_FORMAT_MCAP, scene_hz=scene_hz or 0.0
                )
                summary: runs_pb2.ExportSummary | None = None
                with open(tmp, "wb") as f:
                    for m in self._c._stream(self._c._runs.ExportRun, req):
                        f.write(m.data)
                        if m.HasField("summary"):
                            summary = m.summary
                if summary is None:
                    raise BellowsError("the export ended without its summary", "DATA_LOSS")
                os.replace(tmp, final)
                return ExportSummary(str(final), fmt, summary.samples, summary.bytes, dict(summary.messages_per_topic))
            frame = self._accumulate(run_id).frame()
            if fmt == "csv":
                frame.to_csv(tmp, index=False)
            else:
                _parquet(frame, tmp)
            os.replace(tmp, final)
            return ExportSummary(str(final), fmt, len(frame), final.stat().st_size)
        finally:
            tmp.unlink(missing_ok=True)

    def reestimate(self, run_id: int, calibration: int, *, timeout: float | None = None) -> ReEstimate:
        """The run's estimates recomputed under stored version ``calibration``
        (0: the model default), compared with those recorded."""
        req = runs_pb2.ReEstimateRequest(run_id=run_id, calibration_version=calibration)
        return ReEstimate.of(self._c._unary(self._c._runs.ReEstimate, req, timeout_s=timeout or 600))


class Calibrations:
    """Versioned calibrations: ``client.calibrations``. Every method takes
    ``joint`` (default "joint0")."""

    def __init__(self, c: Client) -> None:
        self._c = c

    def list(self, joint: str = "joint0", *, timeout: float | None = None) -> builtins.list[CalibrationInfo]:
        """Every stored version, oldest first."""
        r = self._c._unary(
            self._c._cal.ListCalibrations, calibration_pb2.ListCalibrationsRequest(joint=joint), timeout_s=timeout
        )
        return [CalibrationInfo.of(i) for i in r.calibrations]

    def active(self, joint: str = "joint0", *, timeout: float | None = None) -> int:
        """The active version (0: the model default)."""
        r = self._c._unary(
            self._c._cal.ListCalibrations, calibration_pb2.ListCalibrationsRequest(joint=joint), timeout_s=timeout
        )
        return int(r.active_version)

    def get(self, version: int, joint: str = "joint0", *, timeout: float | None = None) -> Calibration:
        """One version with its document."""
        req = calibration_pb2.GetCalibrationRequest(joint=joint, version=version)
        r = self._c._unary(self._c._cal.GetCalibration, req, timeout_s=timeout)
        return Calibration(CalibrationInfo.of(r.info), calls.parse_document(r.document_json))

    def upload(
        self,
        doc_or_path: calls.Document,
        activate: bool = False,
        *,
        force: bool = False,
        joint: str = "joint0",
        timeout: float | None = None,
    ) -> CalibrationInfo:
        """Validates and stores a document (a dict, JSON text or a path) as a
        new version (admin); ``activate`` makes it the one in use."""
        req = calibration_pb2.UploadCalibrationRequest(joint=joint, document_json=calls.document_json(doc_or_path))
        info = CalibrationInfo.of(self._c._unary(self._c._cal.UploadCalibration, req, timeout_s=timeout).info)
        return self.activate(info.version, force=force, joint=joint) if activate else info

    def activate(
        self, version: int, force: bool = False, *, joint: str = "joint0", timeout: float | None = None
    ) -> CalibrationInfo:
        """Makes ``version`` the one the pipeline uses (admin); ``force``
        past the joint's holdout-RMSE limit."""
        req = calibration_pb2.ActivateCalibrationRequest(joint=joint, version=version, force=force)
        return CalibrationInfo.of(self._c._unary(self._c._cal.ActivateCalibration, req, timeout_s=timeout).info)

    def rollback(self, joint: str = "joint0", *, timeout: float | None = None) -> int:
        """Activates the version active before this one; returns it."""
        req = calibration_pb2.RollbackCalibrationRequest(joint=joint)
        return int(self._c._unary(self._c._cal.RollbackCalibration, req, timeout_s=timeout).active_version)

    def export(
        self,
        version: int,
        path: str | os.PathLike[str] | None = None,
        *,
        joint: str = "joint0",
        timeout: float | None = None,
    ) -> dict[str, Any]:
        """A version's document, for another server or an archive; also written to ``path`` if given."""
        req = calibration_pb2.ExportCalibrationRequest(joint=joint, version=version)
        text = self._c._unary(self._c._cal.ExportCalibration, req, timeout_s=timeout).document_json
        if path is not None:
            with open(path, "w") as f:
                f.write(text)
        return calls.parse_document(text)

    def fit(
        self,
        runs: Sequence[int],
        holdout: Sequence[int] | float | None = None,
        *,
        activate: bool = False,
        force: bool = False,
        joint: str = "joint0",
        timeout: float | None = None,
    ) -> FitResult:
        """Fits a new version on recorded runs (admin). ``holdout`` is a list
        of runs to verify on, or the fraction of samples held out (0.2)."""
        req = calls.fit_request(joint, runs, holdout, activate, force)
        r = self._c._unary(self._c._cal.FitCalibration, req, timeout_s=timeout or 600)
        return FitResult(CalibrationInfo.of(r.info), FitReport.of(r.report))

    def capture(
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
        """Runs the calibration procedure (Section IV-A) on the joint and fits
        the result (admin); ``progress`` is called with each report."""
        req = calls.capture_request(joint, duration_s, verify_s, payloads_kg, hold_s, dp_max_pa, seed, activate, force)
        for m in self._c._stream(self._c._cal.CaptureCalibration, req):
            if m.HasField("progress") and progress is not None:
                progress(CaptureProgress.of(m.progress))
            elif m.HasField("result"):
                r = m.result
                return FitResult(CalibrationInfo.of(r.info), FitReport.of(r.report), r.run_id)
        raise BellowsError("the capture ended without a result", "ABORTED")


class Control:
    """Closed-loop control: ``client.control``."""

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
        """A control session, as a context manager: it holds the joint's
        lease, sends heartbeats on its own, and on leaving the block (an
        exception included) finishes, so the joint goes to its safe state.
        ``feedback`` is "inductance" or "imu"; without a first setpoint the
        joint holds where it is."""
        return ControlSession(
            self._c, calls.open_request(joint, feedback, label, _rad(u_deg), _rad(v_deg)), heartbeat_s
        )

    def stop(self, joint: str = "joint0", *, timeout: float | None = None) -> SafeState:
        """Ends any session and puts every bellows of the joint in its safe state."""
        return SafeState.of_stop(
            self._c._unary(self._c._control.Stop, control_pb2.StopRequest(joint=joint), timeout_s=timeout)
        )

    def set_pressures(
        self, pressures_pa: Sequence[float], joint: str = "joint0", *, timeout: float | None = None
    ) -> list[float]:
        """Open-loop pressures P1…P4 (refused while a session holds the joint); returns them as clamped."""
        req = control_pb2.SetPressuresRequest(joint=joint, pressures_pa=list(pressures_pa))
        return list(self._c._unary(self._c._control.SetPressures, req, timeout_s=timeout).pressures_pa)

    def config(self, joint: str = "joint0", *, timeout: float | None = None) -> dict[str, Any]:
        """The joint's controller configuration (gains, limits, timing), as bellows.v1's JSON."""
        r = self._c._unary(
            self._c._control.GetControllerConfig, control_pb2.GetControllerConfigRequest(joint=joint), timeout_s=timeout
        )
        return json_format.MessageToDict(r.config, preserving_proto_field_name=True)


def _rad(deg: float | None) -> float | None:
    import math

    return None if deg is None else math.radians(deg)


_CLOSE = object()


class ControlSession:
    """An open control session (see ``Control.session``)."""

    def __init__(self, c: Client, open_req: control_pb2.ControlRequest, heartbeat_s: float) -> None:
        self._c = c
        self._open = open_req
        self._heartbeat_s = heartbeat_s
        self._out: queue.Queue[object] = queue.Queue()
        self._opened = threading.Event()
        self._done = threading.Event()
        self._lock = threading.Lock()
        self.joint = open_req.open.joint
        self.run_id: int | None = None
        self.config: dict[str, Any] = {}
        self.last_tick: Tick | None = None
        self.ticks = 0
        self.ended: SafeState | None = None
        self.error: BellowsError | None = None
        self._call: Any = None

    def _requests(self) -> Iterator[control_pb2.ControlRequest]:
        while True:
            m = self._out.get()
            if m is _CLOSE:
                return
            assert isinstance(m, control_pb2.ControlRequest)  # only requests and _CLOSE are queued
            yield m

    def _read(self) -> None:
        try:
            for r in self._call:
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
            if not (isinstance(e, grpc.Call) and e.code() == grpc.StatusCode.CANCELLED and self.ended is not None):
                self.error = from_rpc(e)
        finally:
            self._done.set()
            self._opened.set()
            self._out.put(_CLOSE)

    def _beat(self) -> None:
        while not self._done.wait(self._heartbeat_s):
            self._out.put(calls.HEARTBEAT)

    def __enter__(self) -> ControlSession:
        self._out.put(self._open)
        self._call = self._c._control.Control(self._requests(), metadata=self._c._metadata)
        threading.Thread(target=self._read, name="bellows-control-read", daemon=True).start()
        if not self._opened.wait(self._c.timeout_s) or self.run_id is None:
            self._call.cancel()
            raise self.error or Unavailable("the control session did not open", "UNAVAILABLE")
        threading.Thread(target=self._beat, name="bellows-control-heartbeat", daemon=True).start()
        return self

    def _send(self, m: control_pb2.ControlRequest) -> None:
        if self._done.is_set():
            why = self.ended.reason if self.ended else (self.error.message if self.error else "closed")
            raise FailedPrecondition(f"the control session has ended ({why})", "FAILED_PRECONDITION")
        self._out.put(m)

    def set(
        self,
        u_deg: float | None = None,
        v_deg: float | None = None,
        *,
        u_rad: float | None = None,
        v_rad: float | None = None,
    ) -> None:
        """Moves the setpoint: the whole joint's (u, v), in degrees or radians."""
        self._send(calls.setpoint(u_deg, v_deg, u_rad, v_rad))

    def trajectory(self, points_deg: Sequence[tuple[float, float, float]]) -> None:
        """A timed sequence of (t_s, u_deg, v_deg) setpoints, t_s from now."""
        self._send(calls.trajectory(points_deg))

    def close(self, timeout_s: float = 5.0) -> SafeState | None:
        """Finishes the session (the joint goes to its safe state) and waits
        for the server to say so; returns how it ended."""
        if not self._done.is_set():
            self._out.put(calls.FINISH)
            if not self._done.wait(timeout_s):
                # The server ends a session whose client is gone, safe state included.
                self._call.cancel()
                self._done.wait(timeout_s)
        return self.ended

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
