"""The synchronous client against a real bellowsd on the simulated joint."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import time
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

import bellows_client as bc
from bellows_client import column_names

from .conftest import Bellowsd


def wait_for(what: str, check: Any, timeout_s: float = 20.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = check()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout_s} s")


def test_joints_and_a_pose_in_si_units(server: Bellowsd) -> None:
    with bc.Client(server.address) as c:
        joints = c.joints()
        assert [j.name for j in joints] == ["joint0"]
        j = wait_for("the joint connects", lambda: (x := c.joint("joint0")).device_state == "connected" and x)
        assert j.counters["samples"] > 0 and j.epoch > 0
        # The simulated bridge was reset by the server's open of its port, as an Arduino's DTR does.
        assert j.bridge["boots"] == 1 and j.bridge["reset_cause"] == "external", j.bridge
        assert j.counters["bridge_reboots"] == 0 and j.counters["chip_reconfigures"] == 0
        p = wait_for("a pose", lambda: c.pose("joint0"))
        assert len(p.inductance_h) == 4 and all(5e-6 < x < 5e-5 for x in p.inductance_h)
        assert abs(p.overall.u_rad) < math.pi / 2 and p.overall.u_deg == pytest.approx(math.degrees(p.overall.u_rad))
        assert 0.15 < p.tip_position_m[2] <= 0.197, "the tip sits about one cable length up"
        assert p.quality.valid and p.acquired_time.tzinfo is not None
        d = p.to_dict()
        assert d["overall"]["u_rad"] == p.overall.u_rad and d["quality"]["valid"] is True
        json.dumps(d, default=str)  # plain values all the way down
        assert c.joint("joint0", timeout=10).name == "joint0"


def test_a_pose_stream_delivers_in_order_and_honours_its_rate(server: Bellowsd) -> None:
    with bc.Client(server.address) as c:
        poses = [x for x in itertools.islice(c.stream_poses("joint0", policy="queue", queue_depth=1024), 300)]
        assert all(isinstance(x, bc.Pose) for x in poses)
        seqs = [x.sequence for x in poses if isinstance(x, bc.Pose)]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        t0 = time.monotonic()
        slow = list(itertools.islice(c.stream_poses("joint0", max_rate_hz=20.0), 20))
        elapsed = time.monotonic() - t0
        assert elapsed > 0.8, f"20 poses at 20 Hz arrived in {elapsed:.2f} s"
        assert len(slow) == 20


def test_a_raw_stream_has_four_channels(server: Bellowsd) -> None:
    with bc.Client(server.address) as c:
        raws = list(itertools.islice(c.stream_raw("joint0", decimation=2), 50))
        samples = [r for r in raws if isinstance(r, bc.RawSample)]
        assert len(samples) == 50
        assert all(len(r.channels) == 4 for r in samples)
        assert all(ch.frequency_hz and 1e6 < ch.frequency_hz < 1e7 for r in samples for ch in r.channels)
        steps = {b.sequence - a.sequence for a, b in itertools.pairwise(samples)}
        assert steps == {2}, steps


def test_a_pose_stream_resumes_across_a_server_restart(own_server: Bellowsd) -> None:
    with bc.Client(own_server.address) as c:
        stream = c.stream_poses("joint0", policy="queue", patience_s=60)
        before = [next(stream) for _ in range(100)]
        last = before[-1]
        assert isinstance(last, bc.Pose)
        own_server.stop()
        own_server.start()
        # What the old server sent before it stopped may still be on its
        # way (more of it the slower this process reads): read up to the new
        # epoch's first pose, as far as the old epoch could have got.
        after: list[bc.Pose | bc.Gap] = []
        for x in itertools.islice(stream, 20_000):
            after.append(x)
            if isinstance(x, bc.Pose) and x.epoch != last.epoch:
                break
        gaps = [i for i, x in enumerate(after) if isinstance(x, bc.Gap)]
        assert gaps, "a restart loses poses, and the stream says so"
        old = [x for x in after[: gaps[0]] if isinstance(x, bc.Pose)]
        assert [p.sequence for p in old] == list(range(last.sequence + 1, last.sequence + 1 + len(old))), (
            "before the gap, the old epoch's poses go on in order"
        )
        assert all(p.epoch == last.epoch for p in old)
        new = after[-1]
        assert isinstance(new, bc.Pose) and new.epoch != last.epoch, "the stream goes on in the new epoch"
        assert all(isinstance(x, bc.Gap) for x in after[gaps[0] : -1]), "after the gap, only the new epoch"


def test_a_raw_stream_reconnects_across_a_server_restart_and_reports_the_loss(own_server: Bellowsd) -> None:
    with bc.Client(own_server.address) as c:
        stream = c.stream_raw("joint0", patience_s=60)
        before = [next(stream) for _ in range(50)]
        last = before[-1]
        assert isinstance(last, bc.RawSample)
        own_server.stop()
        own_server.start()
        after = list(itertools.islice(stream, 150))
        # Samples the old server sent before it stopped come first, in order
        # (how many depends on how long the stop took), then the gap.
        old = [
            x
            for x in itertools.takewhile(lambda x: isinstance(x, bc.RawSample) and x.epoch == last.epoch, after)
            if isinstance(x, bc.RawSample)
        ]
        assert [x.sequence for x in old] == list(range(last.sequence + 1, last.sequence + 1 + len(old)))
        rest = after[len(old) :]
        assert isinstance(rest[0], bc.Gap) and rest[0].reason == "server restarted", rest[0]
        assert rest[0].first_sequence == (old[-1].sequence if old else last.sequence) + 1
        assert len(rest) > 10 and all(isinstance(x, bc.RawSample) and x.epoch != last.epoch for x in rest[1:])


def test_errors_are_one_family_with_the_servers_message(server: Bellowsd) -> None:
    with bc.Client(server.address) as c:
        with pytest.raises(bc.NotFound, match="nope"):
            c.pose("nope")
        with pytest.raises(bc.NotFound) as e:
            c.runs.get(987654)
        assert "987654" in e.value.message and e.value.code == "NOT_FOUND"
        with pytest.raises(bc.InvalidArgument):
            c.calibrations.upload({"not": "a calibration"})
        with pytest.raises(bc.BellowsError):
            c.control.set_pressures([1.0, 2.0])
    with bc.Client("127.0.0.1:1", timeout_s=2) as dead, pytest.raises(bc.Unavailable):
        dead.joints()


def test_tokens_and_tls_unauthenticated_and_permission_denied(tmp_path: Path) -> None:
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    openssl = ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    openssl += ["-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=localhost"]
    openssl += ["-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"]
    subprocess.run(openssl, check=True, capture_output=True)
    (tmp_path / "bellowsd.toml").write_text(
        f"""
[[tokens]]
name = "viewer"
token = "viewer-secret-0123456789"
role = "viewer"

[tls]
cert = "{cert}"
key = "{key}"
"""
    )
    s = Bellowsd(tmp_path, ["--config", str(tmp_path / "bellowsd.toml")])
    try:
        url = f"https://{s.address}"
        with bc.Client(url, token="viewer-secret-0123456789", tls_ca=cert) as c:
            assert c.joints()[0].name == "joint0"
            with pytest.raises(bc.PermissionDenied):
                c.runs.start("joint0", "not a viewer's to start")
        with bc.Client(url, token="wrong-secret-0123456789", tls_ca=cert) as c, pytest.raises(bc.Unauthenticated):
            c.joints()
        with bc.Client(url, tls_ca=cert) as c, pytest.raises(bc.Unauthenticated):
            c.joints()
    finally:
        s.stop()


def _controlled_run(c: bc.Client, seconds: float = 2.0) -> int:
    run = c.runs.start("joint0", "python test", notes="from pytest")
    with c.control.session("joint0", feedback="imu", u_deg=10.0, v_deg=-5.0, label="python test") as s:
        time.sleep(seconds / 2)
        s.set(u_deg=-5.0, v_deg=5.0)
        time.sleep(seconds / 2)
    c.runs.stop(run)
    return run


def test_runs_start_list_get_events_reestimate_delete(server: Bellowsd) -> None:
    with bc.Client(server.address) as c:
        run = _controlled_run(c, 1.0)
        r = c.runs.get(run)
        assert (r.run_id, r.label, r.notes, r.state) == (run, "python test", "from pytest", "COMPLETED")
        assert r.sample_count > 100 and r.has_error_summary and r.imu_samples > 0
        # The model-default calibration against the simulated IMU: degrees, not tens of them.
        assert r.rms_imu_error_deg is not None and 0 < r.rms_imu_error_deg < 30
        assert r.config_snapshot, "the configuration snapshot is parsed"
        listed = c.runs.list(joint="joint0", label="python test", state="completed")
        assert run in [x.run_id for x in listed]
        assert r.start_time is not None
        assert run not in [x.run_id for x in c.runs.list(start_after=r.start_time + timedelta(seconds=1))]
        kinds = [e.kind for e in c.runs.events(run)]
        assert "control_start" in kinds and "setpoint" in kinds and "control_end" in kinds
        re = c.runs.reestimate(run, 0)
        assert re.run_id == run and re.samples > 0 and re.rms_difference_deg < 1e-6, "same calibration, same estimate"
        c.runs.delete(run)
        with pytest.raises(bc.NotFound):
            c.runs.get(run)


def _shape(v: object) -> object:
    """A value's keys and kinds, recursively: what two clients' JSON must share."""
    if isinstance(v, dict):
        return {k: _shape(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_shape(x) for x in v[:1]]
    if isinstance(v, bool):
        return "bool"
    # JSON has no NaN: serde writes null.
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "null"
    if isinstance(v, int | float):
        return "number"
    return type(v).__name__


def test_the_clis_pose_json_has_the_python_poses_fields(server: Bellowsd, cli: Path) -> None:
    with bc.Client(server.address) as c:
        ours = c.pose("joint0")
    out = subprocess.run(
        [str(cli), "--server", server.url, "pose", "--joint", "joint0", "--json"], check=True, capture_output=True
    )
    theirs = json.loads(out.stdout)
    mine = ours.to_dict()
    # Times are RFC 3339 in the CLI's JSON, datetimes in Python's.
    for name in ("acquired_time", "host_time"):
        assert datetime.fromisoformat(theirs[name]).tzinfo is not None, theirs[name]
        mine[name] = theirs[name]
    assert _shape(theirs) == _shape(mine)
    assert theirs["epoch"] == ours.epoch and theirs["sequence"] >= ours.sequence


def test_read_equals_the_clis_csv_export(server: Bellowsd, cli: Path, tmp_path: Path) -> None:
    with bc.Client(server.address) as c:
        run = _controlled_run(c)
        df = c.runs.read(run)
        raw = c.runs.read_arrays(run)
    out = tmp_path / "run.csv"
    subprocess.run(
        [str(cli), "--server", server.url, "runs", "export", str(run), "--format", "csv", "--out", str(out)], check=True
    )
    csv = pd.read_csv(out, dtype=str, keep_default_na=False)
    assert list(df.columns) == list(csv.columns) == column_names()
    assert len(df) == len(csv) > 500
    for name in df.columns:
        ours, theirs = df[name], csv[name]
        if name == "time":
            assert (ours == pd.to_datetime(theirs, utc=True, format="ISO8601")).all()
        elif ours.dtype == "float64":
            np.testing.assert_array_equal(
                ours.to_numpy(), theirs.replace("", "nan").astype(float).to_numpy(), err_msg=name
            )
        elif str(ours.dtype) in ("boolean", "bool"):
            assert ours.map(lambda v: "" if v is pd.NA else str(bool(v)).lower()).tolist() == theirs.tolist(), name
        elif ours.dtype.kind in "ui":
            assert ours.astype(str).tolist() == theirs.tolist(), name
        else:
            assert ours.fillna("").tolist() == theirs.tolist(), name
    # Both forms carry the same values, and the controlled part of the run has its setpoint and pressures.
    assert raw["sequence"].tolist() == df["sequence"].tolist()
    assert (~np.isnan(raw["u_setpoint_rad"])).sum() > 100 and (~np.isnan(raw["p2_cmd_pa"])).sum() > 100
    with bc.Client(server.address) as c:
        t = df["time"]
        part = c.runs.read(run, start=t.iloc[100].to_pydatetime(), end=t.iloc[200].to_pydatetime(), every=10)
        assert part["sequence"].tolist() == df["sequence"].iloc[100:200:10].tolist()
        c.runs.delete(run)


def test_read_equals_pandas_read_parquet_of_the_clis_export(server: Bellowsd, cli: Path, tmp_path: Path) -> None:
    with bc.Client(server.address) as c:
        run = _controlled_run(c, 1.0)
        df = c.runs.read(run)
        by_time = c.runs.read(run, index="time")
        with pytest.raises(ValueError, match="index"):
            c.runs.read(run, index="sequence")
    out = tmp_path / "run.parquet"
    subprocess.run(
        [str(cli), "--server", server.url, "runs", "export", str(run), "--format", "parquet", "--out", str(out)],
        check=True,
    )
    pq = pd.read_parquet(out)
    assert {n: str(t) for n, t in df.dtypes.items()} == {n: str(t) for n, t in pq.dtypes.items()}
    pd.testing.assert_frame_equal(df, pq)
    assert by_time.index.name == "time" and (by_time.index == df["time"]).all()


def test_exports_write_mcap_csv_and_parquet_whole(server: Bellowsd, tmp_path: Path) -> None:
    with bc.Client(server.address) as c:
        run = _controlled_run(c, 1.0)
        n = c.runs.get(run).sample_count
        m = c.runs.export(run, tmp_path / "run.mcap")
        assert m.samples == n and m.messages_per_topic["/joint0/pose"] == n
        assert (tmp_path / "run.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
        s = c.runs.export(run, tmp_path / "run.csv", format="csv")
        assert s.samples == n and pd.read_csv(tmp_path / "run.csv").shape == (n, 56)
        p = c.runs.export(run, tmp_path / "run.parquet", format="parquet")
        assert pd.read_parquet(tmp_path / "run.parquet")["sequence"].tolist() == c.runs.read(run)["sequence"].tolist()
        assert p.samples == n
        with pytest.raises(bc.NotFound):
            c.runs.export(987654, tmp_path / "none.mcap")
        assert not list(tmp_path.glob("*.partial")) and not (tmp_path / "none.mcap").exists()
        c.runs.delete(run)


def test_calibrations_capture_fit_upload_activate_rollback_export(own_server: Bellowsd, tmp_path: Path) -> None:
    with bc.Client(own_server.address) as c:
        assert c.calibrations.list("joint0") == [] and c.calibrations.active("joint0") == 0
        seen: list[bc.CaptureProgress] = []
        cap = c.calibrations.capture(6.0, verify_s=2.0, hold_s=0.3, seed=3, progress=seen.append)
        assert seen and seen[-1].fraction <= 1 and {p.phase for p in seen} >= {"capture"}
        assert [p.fraction for p in seen] == sorted(p.fraction for p in seen)
        assert cap.run_id and cap.info.version == 1 and cap.report.fit_samples > 1000
        assert cap.report.two_variable_rmse_deg < 5
        fit = c.calibrations.fit([cap.run_id], holdout=0.25)
        assert fit.info.version == 2 and fit.info.source_runs == [cap.run_id] and fit.report.holdout_samples > 0
        doc = c.calibrations.export(2, tmp_path / "v2.json")
        assert json.loads((tmp_path / "v2.json").read_text()) == doc
        # The same document again is the same version (stored by content), now active.
        up = c.calibrations.upload(tmp_path / "v2.json", activate=True, force=True)
        assert up.version == 2 and up.active and up.content_hash == fit.info.content_hash
        assert c.calibrations.get(2).document == doc
        assert c.calibrations.active() == 2
        assert c.calibrations.activate(1, force=True).active and c.calibrations.active() == 1
        assert c.calibrations.rollback() == 2
        assert [i.version for i in c.calibrations.list()] == [1, 2]
        wait_for("poses under version 2", lambda: c.pose().calibration == 2)
        with pytest.raises(bc.NotFound):
            c.calibrations.get(7)


def test_a_control_session_steers_heartbeats_and_ends_safe_when_the_block_raises(server: Bellowsd) -> None:
    with bc.Client(server.address) as c:
        base = c.control.config()["p_base_pa"]
        with (
            pytest.raises(RuntimeError, match="the experiment broke"),
            c.control.session(feedback="imu", u_deg=15.0) as s,
        ):
            assert s.run_id and s.config["p_base_pa"] == base
            # Longer than the deadman (250 ms) with nothing but the session's own heartbeats.
            time.sleep(1.5)
            assert s.ended is None, "the heartbeat kept the session alive"
            assert c.joint().control_holder != ""
            s.set(u_deg=20.0, v_deg=0.0)
            wait_for(
                "the new setpoint",
                lambda: s.last_tick and s.last_tick.setpoint_u_rad == pytest.approx(math.radians(20)),
            )
            assert s.ticks > 50
            raise RuntimeError("the experiment broke")
        assert s.ended is not None and s.ended.reason == "FINISHED"
        assert s.ended.safe_state_acknowledged and s.ended.safe_pressures_pa == pytest.approx([base] * 4, rel=1e-3)
        j = c.joint()
        assert j.control_holder == "" and j.commanded_pressure_pa == pytest.approx([base] * 4, rel=1e-3)
        with pytest.raises(bc.FailedPrecondition, match="ended"):
            s.set(u_deg=1.0)
        assert c.control.set_pressures([2.1e5, 2.0e5, 2.0e5, 2.0e5]) == pytest.approx([2.1e5, 2.0e5, 2.0e5, 2.0e5])
        stop = c.control.stop()
        assert not stop.session_ended and stop.safe_state_acknowledged


def test_a_second_session_is_refused_while_one_holds_the_lease(server: Bellowsd) -> None:
    with bc.Client(server.address) as c, c.control.session(feedback="imu") as s:
        with bc.Client(server.address) as other, pytest.raises(bc.BellowsError) as e, other.control.session():
            pass
        assert e.value.code in ("FAILED_PRECONDITION", "ABORTED", "RESOURCE_EXHAUSTED"), e.value
        assert s.ended is None
    assert s.ended is not None and s.ended.reason == "FINISHED"
