"""The asyncio twin: the same names, awaited, against the same bellowsd."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

import bellows_client as bc
import bellows_client.aio as aio

from .conftest import Bellowsd


async def first(it: Any, n: int) -> list[Any]:
    out = []
    async for x in it:
        out.append(x)
        if len(out) == n:
            break
    return out


def test_the_aio_client_has_the_sync_clients_names() -> None:
    for cls, twin in [(bc.Client, aio.Client), (bc.Runs, aio.Runs), (bc.Calibrations, aio.Calibrations)]:
        public = {n for n in dir(cls) if not n.startswith("_")}
        assert public <= set(dir(twin)), public - set(dir(twin))
    assert {"session", "stop", "set_pressures", "config"} <= set(dir(aio.Control))
    assert {"set", "trajectory", "close"} <= set(dir(aio.ControlSession))


def test_joints_poses_and_streams(server: Bellowsd) -> None:
    async def go() -> None:
        async with aio.Client(server.address) as c:
            assert [j.name for j in await c.joints()] == ["joint0"]
            assert (await c.joint()).device_state == "connected"
            p = await c.pose()
            assert isinstance(p, bc.Pose) and p.quality.valid
            poses = await first(c.stream_poses(policy="queue"), 100)
            seqs = [x.sequence for x in poses]
            assert seqs == sorted(seqs) and len(seqs) == 100
            raws = await first(c.stream_raw(), 20)
            assert all(isinstance(r, bc.RawSample) and len(r.channels) == 4 for r in raws)
            with pytest.raises(bc.NotFound):
                await c.pose("nope")

    asyncio.run(go())


def test_a_pose_stream_resumes_across_a_server_restart(own_server: Bellowsd) -> None:
    async def go() -> None:
        async with aio.Client(own_server.address) as c:
            stream = c.stream_poses(policy="queue", patience_s=60)
            before = await first(stream, 50)
            await asyncio.to_thread(own_server.stop)
            await asyncio.to_thread(own_server.start)
            after = await first(stream, 100)
            assert any(isinstance(x, bc.Gap) for x in after)
            assert any(isinstance(x, bc.Pose) and x.epoch != before[-1].epoch for x in after)

    asyncio.run(go())


def test_runs_control_and_calibrations(own_server: Bellowsd, tmp_path: Path) -> None:
    async def go() -> None:
        async with aio.Client(own_server.address) as c:
            run = await c.runs.start("joint0", "aio")
            base = (await c.control.config())["p_base_pa"]
            with pytest.raises(RuntimeError):
                async with c.control.session(feedback="imu", u_deg=10.0) as s:
                    await asyncio.sleep(1.0)
                    await s.set(u_deg=-10.0, v_deg=5.0)
                    await s.trajectory([(0.2, 0.0, 0.0)])
                    await asyncio.sleep(0.6)
                    assert s.ended is None and s.ticks > 40
                    raise RuntimeError("leave")
            assert s.ended is not None and s.ended.reason == "FINISHED"
            assert s.ended.safe_pressures_pa == pytest.approx([base] * 4, rel=1e-3)
            assert (await c.joint()).control_holder == ""
            stopped = await c.runs.stop(run)
            assert stopped.state == "COMPLETED"
            assert run in [r.run_id for r in await c.runs.list(label="aio")]
            assert (await c.runs.get(run)).controlled_samples > 0
            assert "setpoint" in [e.kind for e in await c.runs.events(run)]
            df = await c.runs.read(run)
            arrays = await c.runs.read_arrays(run, every=2)
            assert len(df) == stopped.sample_count and len(arrays["sequence"]) == math.ceil(len(df) / 2)
            m = await c.runs.export(run, tmp_path / "run.mcap")
            assert m.samples == len(df)
            assert (await c.runs.export(run, tmp_path / "run.csv", format="csv")).samples == len(df)
            assert (await c.runs.reestimate(run, 0)).samples > 0
            assert await c.control.set_pressures([2e5] * 4) == pytest.approx([2e5] * 4)
            assert (await c.control.stop()).safe_state_acknowledged

            cap = await c.calibrations.capture(5.0, verify_s=1.5, hold_s=0.3, seed=5)
            assert cap.info.version == 1 and cap.run_id
            fit = await c.calibrations.fit([cap.run_id], holdout=[run])
            assert fit.info.holdout_runs == [run]
            doc = await c.calibrations.export(fit.info.version)
            assert (await c.calibrations.upload(doc)).version == fit.info.version
            await c.calibrations.activate(fit.info.version, force=True)
            assert (await c.calibrations.get(fit.info.version)).info.active
            assert await c.calibrations.active() == fit.info.version
            assert await c.calibrations.rollback() == 0
            assert [i.version for i in await c.calibrations.list()] == [1, 2]
            with pytest.raises(bc.FailedPrecondition):
                await c.runs.delete(cap.run_id)
            await c.runs.delete(cap.run_id, force=True)

    asyncio.run(go())
