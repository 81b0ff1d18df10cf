"""Regenerates the gRPC stubs in src/bellows_client/_proto from ../../proto.

The stubs are committed, so that `pip install ./clients/python` (or a source
distribution) never needs protoc or the repository's proto folder; a test
(tests/test_stubs.py) runs this into a scratch folder and fails on any
difference, so they never drift from the .proto files.

    python tools/generate_stubs.py [--out DIR]

Needs the pinned tools of requirements-dev.txt: grpcio-tools (protoc and the
well-known types) and mypy-protobuf (typed .pyi files for mypy --strict).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
PROTO_ROOT = HERE.parent.parent / "proto" / "proto"
PACKAGE = "bellows_client._proto"
FILES = ["joint", "runs", "control", "calibration"]

# protoc names modules by the .proto's path (bellows.v1.joint_pb2); inside
# this package they live one level down. Only module references end in _pb2,
# so this never touches type names (bellows.v1.Pose) or serialized descriptors.
MODULE_REF = re.compile(r"(?<![\w./'\"])bellows\.v1\.(\w+_pb2(?:_grpc)?)\b")
FROM_IMPORT = re.compile(r"^from bellows\.v1 import ", re.MULTILINE)


def relocate(text: str) -> str:
    text = FROM_IMPORT.sub(f"from {PACKAGE}.bellows.v1 import ", text)
    return MODULE_REF.sub(lambda m: f"{PACKAGE}.bellows.v1.{m.group(1)}", text)


def generate(out: Path) -> None:
    import grpc_tools

    well_known = Path(grpc_tools.__file__).resolve().parent / "_proto"
    bindir = Path(sys.executable).parent
    env = dict(os.environ, PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}")
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{well_known}",
            f"--python_out={tmp}",
            f"--grpc_python_out={tmp}",
            f"--mypy_out={tmp}",
            f"--mypy_grpc_out={tmp}",
            *[str(PROTO_ROOT / "bellows" / "v1" / f"{f}.proto") for f in FILES],
        ]
        subprocess.run(cmd, check=True, env=env)
        src = Path(tmp) / "bellows" / "v1"
        dst = out / "bellows" / "v1"
        if (out / "bellows").exists():
            shutil.rmtree(out / "bellows")
        dst.mkdir(parents=True)
        for f in sorted(src.iterdir()):
            (dst / f.name).write_text(relocate(f.read_text()))
        for d in (out / "bellows", dst):
            (d / "__init__.py").write_text("")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=HERE / "src" / "bellows_client" / "_proto")
    generate(ap.parse_args().out)


if __name__ == "__main__":
    main()
