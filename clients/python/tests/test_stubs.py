"""The committed stubs are exactly what proto/ generates today."""

from __future__ import annotations

import filecmp
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parents[1]
COMMITTED = HERE / "src" / "bellows_client" / "_proto"


def test_the_committed_stubs_are_what_the_protos_generate(tmp_path: Path) -> None:
    for tool in ("grpc_tools", "mypy_protobuf"):
        if importlib.util.find_spec(tool) is None:
            pytest.fail(f"{tool} is missing: pip install -r requirements-dev.txt")
    subprocess.run([sys.executable, str(HERE / "tools" / "generate_stubs.py"), "--out", str(tmp_path)], check=True)
    fresh = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    ours = sorted(
        p.relative_to(COMMITTED)
        for p in (COMMITTED / "bellows").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    )
    assert fresh == ours, "files differ: run python tools/generate_stubs.py"
    differ = [str(p) for p in fresh if not filecmp.cmp(tmp_path / p, COMMITTED / p, shallow=False)]
    assert not differ, f"{differ} differ from proto/: run python tools/generate_stubs.py and commit the result"
