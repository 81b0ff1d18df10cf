"""The README's ten-line example runs as written (against the test's server)."""

from __future__ import annotations

import contextlib
import io
import re
import time

import bellows_client as bc

from .conftest import REPO, Bellowsd


def test_the_readmes_example_runs(server: Bellowsd) -> None:
    text = (REPO / "clients" / "python" / "README.md").read_text()
    code = re.search(r"## Ten lines\n\n```python\n(.*?)```", text, re.DOTALL)
    assert code, "the README has a ten-line example"
    lines = [line for line in code.group(1).splitlines() if line.strip()]
    assert len(lines) <= 11, f"{len(lines)} lines"
    with bc.Client(server.address) as c:
        run = c.runs.start("joint0", "readme")
        time.sleep(0.3)
        c.runs.stop(run)
    out = io.StringIO()
    scope: dict[str, object] = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code.group(1).replace("127.0.0.1:50051", server.address), "README.md", "exec"), scope)
    printed = out.getvalue().splitlines()
    assert len(printed) == 101, printed[:3]
    assert len(scope["df"]) > 0  # type: ignore[arg-type]
