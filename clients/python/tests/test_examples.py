"""Each example in examples/python runs against the simulated joint."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import bellows_client as bc

from .conftest import REPO, Bellowsd

EXAMPLES = REPO / "examples" / "python"


def run(script: str, server: Bellowsd, *args: str, timeout_s: float = 120) -> str:
    env = {**os.environ, "BELLOWS_SERVER": server.address, "MPLBACKEND": "Agg"}
    env.pop("DISPLAY", None)
    p = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *args], env=env, capture_output=True, text=True, timeout=timeout_s
    )
    assert p.returncode == 0, f"{script} failed:\n{p.stdout}\n{p.stderr}"
    return p.stdout


def is_png(path: Path) -> bool:
    return path.is_file() and path.stat().st_size > 10_000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_follow_plots_the_live_bend_against_the_imu(server: Bellowsd, tmp_path: Path) -> None:
    out = tmp_path / "follow.png"
    said = run("follow.py", server, "--seconds", "3", "--out", str(out))
    assert is_png(out), said
    drawn = int(said.split()[0])
    assert drawn > 100, f"{drawn} poses in 3 s at 100 Hz"


def _steps(c: bc.Client, feedback: str) -> int:
    run = c.runs.start("joint0", f"fig12 {feedback}")
    with c.control.session(feedback=feedback, u_deg=20.0, v_deg=0.0) as s:
        time.sleep(1.5)
        s.set(u_deg=-10.0, v_deg=15.0)
        time.sleep(1.5)
    c.runs.stop(run)
    return run


def test_plot_run_redraws_fig_12_from_two_runs(server: Bellowsd, tmp_path: Path) -> None:
    with bc.Client(server.address) as c:
        ind, imu = _steps(c, "inductance"), _steps(c, "imu")
    out = tmp_path / "fig12.png"
    said = run("plot_run.py", server, str(ind), "--imu-run", str(imu), "--out", str(out))
    assert is_png(out)
    lines = [line for line in said.splitlines() if "tracking error" in line]
    assert len(lines) == 2, said
    for line in lines:
        rms = float(line.rsplit(" ", 1)[1].rstrip("°"))
        assert 0 < rms < 30, line


def test_calibrate_captures_fits_and_activates(own_server: Bellowsd) -> None:
    said = run(
        "calibrate.py", own_server, "--duration-s", "5", "--verify-s", "1.5", "--hold-s", "0.3", "--max-rmse-deg", "90"
    )
    assert "activated version 1" in said, said
    with bc.Client(own_server.address) as c:
        assert c.calibrations.active() == 1
