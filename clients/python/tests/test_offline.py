"""What needs no server: addresses, the columnar decoding, the error mapping."""

from __future__ import annotations

import math
from typing import Any

import grpc
import numpy as np
import pytest

import bellows_client as bc
from bellows_client import _address, _calls
from bellows_client._columns import Accumulator, column_names
from bellows_client._errors import from_rpc
from bellows_client._proto.bellows.v1 import joint_pb2, runs_pb2


def test_addresses_take_the_clis_forms_and_the_scheme_chooses_tls(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("BELLOWS_SERVER", "BELLOWS_TOKEN", "BELLOWS_TLS_CA"):
        monkeypatch.delenv(var, raising=False)
    t = _address.resolve(None, None, None)
    assert (t.host_port, t.tls, t.token) == ("127.0.0.1:50051", False, None)
    assert _address.resolve("http://h:1", None, None).host_port == "h:1"
    assert _address.resolve("https://h:1/", None, None).tls
    assert _address.resolve("[::1]:7", None, None).host_port == "[::1]:7"
    monkeypatch.setenv("BELLOWS_SERVER", "http://env:9")
    monkeypatch.setenv("BELLOWS_TOKEN", "from-the-environment")
    t = _address.resolve(None, None, None)
    assert (t.host_port, t.token) == ("env:9", "from-the-environment")
    assert _address.metadata(t) == (("authorization", "Bearer from-the-environment"),)
    # An explicit argument wins over the environment.
    assert _address.resolve("x:1", "mine", None).token == "mine"
    for bad in ("ftp://h:1", "h", "http://h:1/path", "http://"):
        with pytest.raises(bc.InvalidArgument):
            _address.resolve(bad, None, None)
    with pytest.raises(bc.InvalidArgument, match="CA certificate"):
        _address.resolve("https://h:1", None, "/nonexistent/ca.pem")


class _Failed(grpc.RpcError, grpc.Call):  # type: ignore[misc]
    def __init__(self, code: grpc.StatusCode, details: str) -> None:
        self._code, self._details = code, details

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


def test_every_status_maps_to_its_exception_with_the_servers_message() -> None:
    cases: list[tuple[grpc.StatusCode, type[bc.BellowsError]]] = [
        (grpc.StatusCode.UNAVAILABLE, bc.Unavailable),
        (grpc.StatusCode.UNAUTHENTICATED, bc.Unauthenticated),
        (grpc.StatusCode.PERMISSION_DENIED, bc.PermissionDenied),
        (grpc.StatusCode.NOT_FOUND, bc.NotFound),
        (grpc.StatusCode.INVALID_ARGUMENT, bc.InvalidArgument),
        (grpc.StatusCode.FAILED_PRECONDITION, bc.FailedPrecondition),
        (grpc.StatusCode.INTERNAL, bc.BellowsError),
    ]
    for code, cls in cases:
        e = from_rpc(_Failed(code, "the server's words"))
        assert type(e) is cls and isinstance(e, bc.BellowsError)
        assert (e.message, e.code) == ("the server's words", code.name)
        assert str(e) == f"{code.name}: the server's words"


def _columns(rows: int, start: int = 0) -> runs_pb2.RunColumns:
    c = runs_pb2.RunColumns(rows=rows, strings=["", "code_zero", "channel 1 rejected: code_zero"])
    nan = math.nan
    for i in range(start, start + rows):
        c.sequence.append(i)
        c.acquired_time_us.append(1_800_000_000_000_000 + i * 1000)
        c.t_s.append(i * 1e-3)
        c.status.append(0x4F)
        c.raw.extend([i, i + 1, i + 2, i + 3])
        c.frequency_hz.extend([4.4e6, nan, 4.5e6, 4.4e6])
        c.inductance_h.extend([1.2e-5, nan, 1.3e-5, 1.1e-5])
        c.quality.extend([0, 0x2000, 0, 0])
        c.channel_flags.extend([0, 1, 0, 0])
        for f in ("distal_u_rad", "distal_v_rad", "proximal_u_rad", "proximal_v_rad", "overall_u_rad", "overall_v_rad"):
            getattr(c, f).append(0.1 * i)
        c.tip_position_m.extend([0.01, 0.02, 0.19])
        c.lateral_displacement_x_m.append(0.01)
        c.lateral_displacement_y_m.append(0.02)
        c.calibration.append(2)
        c.valid.append(i % 2 == 0)
        c.invalid_reasons.append(0 if i % 2 == 0 else 2)
        c.held.append(-1 if i == 0 else 1)
        c.outside_calibrated_range.append(0)
        c.model_default_calibration.append(0)
        c.imu_quaternion.extend([nan] * 4)
        c.imu_bend_rad.extend([nan, nan])
        c.setpoint_u_rad.append(nan)
        c.setpoint_v_rad.append(nan)
        c.pressures_pa.extend([2e5, 2.1e5, 1.9e5, 2e5])
        c.pressures_ack_pa.extend([nan] * 4)
    return c


def test_columnar_batches_join_into_the_csv_exports_columns() -> None:
    def accumulated() -> Accumulator:
        acc = Accumulator()
        acc.add(_columns(3))
        acc.add(_columns(2, start=3))
        return acc

    acc = accumulated()
    a = acc.arrays()
    with pytest.raises(RuntimeError, match="once"):
        acc.frame()
    assert list(a) == column_names() and len(column_names()) == 56
    assert a["sequence"].tolist() == [0, 1, 2, 3, 4]
    assert a["ch2_raw"].tolist() == [2, 3, 4, 5, 6]
    assert np.isnan(a["ch1_inductance_h"]).all() and a["ch0_inductance_h"][0] == 1.2e-5
    assert a["ch1_flags"].tolist() == ["code_zero"] * 5 and a["ch0_flags"].tolist() == [""] * 5
    assert a["invalid_reasons"].tolist() == [
        None,
        "channel 1 rejected: code_zero",
        None,
        "channel 1 rejected: code_zero",
        None,
    ]
    assert np.ma.getmaskarray(a["held"]).tolist() == [True, False, False, False, False]
    assert a["p2_cmd_pa"].tolist() == [2.1e5] * 5 and np.isnan(a["p1_ack_pa"]).all()
    assert str(a["time"][1]) == "2027-01-15T08:00:00.001000"
    frame: Any = accumulated().frame()
    assert list(frame.columns) == column_names()
    assert str(frame["time"].dtype) == "datetime64[us, UTC]"
    assert frame["held"].isna().tolist() == [True, False, False, False, False]
    assert frame["valid"].tolist() == [True, False, True, False, True]


def test_a_malformed_batch_is_refused_not_misread() -> None:
    c = _columns(2)
    del c.t_s[-1]
    with pytest.raises(ValueError, match="t_s has 1 values for 2 rows"):
        Accumulator().add(c)
    c = _columns(2)
    c.channel_flags[0] = 9
    acc = Accumulator()
    acc.add(_columns(1))
    with pytest.raises(ValueError, match="text index"):
        acc.add(c)
    assert acc.rows == 1 and len(acc.arrays()["sequence"]) == 1, "a refused batch leaves nothing behind"


def test_an_empty_read_has_every_column() -> None:
    a = Accumulator().arrays()
    assert list(a) == column_names() and all(len(v) == 0 for v in a.values())


def test_requests_refuse_what_the_server_would_refuse_anyway() -> None:
    with pytest.raises(bc.InvalidArgument, match="policy"):
        _calls.stream_pose_request("joint0", None, "newest", 0, None)
    with pytest.raises(bc.InvalidArgument, match="max_rate_hz"):
        _calls.stream_pose_request("joint0", -1.0, "latest", 0, None)
    r = _calls.stream_pose_request("joint0", 50.0, "queue", 64, (7, 99))
    assert (r.max_rate_hz, r.policy, r.queue_depth, r.resume.epoch, r.resume.last_sequence) == (
        50.0,
        joint_pb2.DELIVERY_POLICY_QUEUE,
        64,
        7,
        99,
    )
    with pytest.raises(bc.InvalidArgument, match="degrees or in radians"):
        _calls.setpoint(1.0, None, 0.1, None)
    assert _calls.setpoint(90.0, None, None, None).setpoint.u_rad == pytest.approx(math.pi / 2)
    with pytest.raises(bc.InvalidArgument, match="holdout"):
        _calls.fit_request("joint0", [1], 1.5, False, False)
    assert list(_calls.fit_request("joint0", [1], [2, 3], False, False).holdout_run_ids) == [2, 3]
    with pytest.raises(bc.InvalidArgument, match="format"):
        _calls.export_format("xlsx")
    with pytest.raises(bc.InvalidArgument, match="not JSON"):
        _calls.document_json("{not json")


def test_a_pose_stream_resumes_after_what_it_yielded() -> None:
    s = _calls.PoseResume(resume=True)
    assert s.point() is None
    m = joint_pb2.StreamPoseResponse(pose=joint_pb2.Pose(sequence=10, epoch=3), missed=2)
    p = s.item(m)
    assert isinstance(p, bc.Pose) and p.missed == 2 and s.point() == (3, 10)
    g = s.item(joint_pb2.StreamPoseResponse(gap=joint_pb2.Gap(first_sequence=11, last_sequence=20, reason="ring")))
    assert isinstance(g, bc.Gap) and s.point() == (3, 20)
    s.item(joint_pb2.StreamPoseResponse(gap=joint_pb2.Gap(first_sequence=21, last_sequence=2**64 - 1, reason="new")))
    assert s.point() is None
    assert _calls.PoseResume(resume=False).point() is None


def test_a_raw_stream_reports_what_a_reconnection_lost() -> None:
    s = _calls.RawResume(decimation=1)
    s.items(joint_pb2.StreamRawResponse(sequence=5, epoch=1))
    s.reconnected = True
    got = s.items(joint_pb2.StreamRawResponse(sequence=9, epoch=1))
    assert got[0] == bc.Gap(6, 8, "stream reconnected") and isinstance(got[1], bc.RawSample)
    s.reconnected = True
    got = s.items(joint_pb2.StreamRawResponse(sequence=1, epoch=2))
    assert got[0] == bc.Gap(10, 2**64 - 1, "server restarted")


def test_the_installed_package_ships_its_types() -> None:
    from pathlib import Path

    root = Path(bc.__file__).parent
    assert (root / "py.typed").is_file()
    for f in ("joint", "runs", "control", "calibration"):
        assert (root / "_proto" / "bellows" / "v1" / f"{f}_pb2.pyi").is_file()
        assert (root / "_proto" / "bellows" / "v1" / f"{f}_pb2_grpc.pyi").is_file()


def test_a_calls_own_timeout_is_the_deadline_grpc_gets(monkeypatch: pytest.MonkeyPatch) -> None:
    # No server: the channel connects only when a call is made, and the stub is replaced.
    seen: list[float] = []

    def get_joint(request: Any, timeout: float, metadata: Any) -> joint_pb2.GetJointResponse:
        seen.append(timeout)
        return joint_pb2.GetJointResponse(joint=joint_pb2.Joint(name=request.joint))

    with bc.Client("127.0.0.1:9", timeout_s=30) as c:
        monkeypatch.setattr(c._joints, "GetJoint", get_joint)
        assert c.joint("arm", timeout=2.5).name == "arm"
        assert c.joint("arm").name == "arm"
    assert seen == [2.5, 30]
