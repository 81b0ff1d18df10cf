"""Fixtures: a bellowsd on the simulated joint, started on a free port for
the tests and stopped after them.

The binaries come from BELLOWSD and BELLOWS_CLI (the Rust test that runs
this suite sets them) or from the workspace's target/debug. Without them the
tests skip, except under CI=true, where nothing may skip.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

import bellows_client as bc

REPO = Path(__file__).resolve().parents[3]


def _binary(env: str, name: str) -> Path:
    p = Path(os.environ.get(env) or REPO / "target" / "debug" / name)
    if not p.is_file():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{p} is missing: build it with cargo build --bin {name} (CI=true: nothing may skip)")
        pytest.skip(f"{p} is missing: cargo build --bin {name}, or set {env}")
    return p


class Bellowsd:
    """One bellowsd process with its own database, on 127.0.0.1."""

    def __init__(self, directory: Path, extra: list[str] | None = None) -> None:
        self.dir = directory
        self.extra = extra or []
        self.port = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self.start()

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    @property
    def url(self) -> str:
        return f"http://{self.address}"

    def start(self) -> None:
        """Starts it; after a stop, on the same port and database."""
        ready = self.dir / "ready.json"
        ready.unlink(missing_ok=True)
        args = [str(_binary("BELLOWSD", "bellowsd")), "--listen", f"127.0.0.1:{self.port}"]
        args += ["--db", str(self.dir / "bellows.db"), "--ready-file", str(ready), "--foxglove", "off", *self.extra]
        log = open(self.dir / "bellowsd.log", "ab")  # noqa: SIM115 (the process keeps it)
        self.proc = subprocess.Popen(args, stdout=log, stderr=log, env={**os.environ, "RUST_LOG": "warn"})
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(
                    f"bellowsd exited with {self.proc.returncode}: {(self.dir / 'bellowsd.log').read_text()}"
                )
            try:
                self.port = int(json.loads(ready.read_text())["grpc"].rsplit(":", 1)[1])
                break
            except (OSError, ValueError, KeyError):
                time.sleep(0.05)
        else:
            raise RuntimeError("bellowsd did not write its ready file in 60 s")
        self.wait_streaming(deadline)

    def wait_streaming(self, deadline: float) -> None:
        """Until joint0's device is connected and has a pose (a TLS server is taken as it comes)."""
        if "--config" in self.extra:
            return
        with bc.Client(self.address, timeout_s=5) as c:
            while time.monotonic() < deadline:
                try:
                    if c.joint("joint0").device_state == "connected" and c.pose("joint0").sequence > 0:
                        return
                except bc.BellowsError:
                    pass
                time.sleep(0.05)
        raise RuntimeError("joint0 did not stream within 60 s of bellowsd's start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Bellowsd]:
    """One bellowsd shared by the tests that leave it as they found it."""
    s = Bellowsd(tmp_path_factory.mktemp("bellowsd"))
    yield s
    s.stop()


@pytest.fixture
def own_server(tmp_path: Path) -> Iterator[Bellowsd]:
    """A bellowsd of the test's own (to restart, or to change its calibration)."""
    s = Bellowsd(tmp_path)
    yield s
    s.stop()


@pytest.fixture(scope="session")
def cli() -> Path:
    return _binary("BELLOWS_CLI", "bellows")
