"""The Python client's figures, printed as one JSON object; run by
``bellows-bench python``, which builds the run and starts the server.

    python tools/bench.py --address HOST:PORT --run RUN [--rounds 3] [--stream-s 10]

- ``read_samples_per_s``: ``runs.read(run)`` into a pandas DataFrame
  (columnar ReadRun), per round, and this process's CPU per sample meanwhile
  (``read_client_cpu_us_per_sample``).
- ``rows_samples_per_s``: the same samples as RunSample messages decoded
  field by field into Python lists: what a client without the columnar form
  would do (on every 6th sample, to keep the bench short).
- ``stream_*``: ``stream_poses`` (queue policy) for ``--stream-s``: poses
  received per second, those the server produced in that time, and this
  process's CPU time (every thread: grpc's included) over the wall time, as
  a fraction of one core.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

# Imported before the clock starts, as in a notebook that already uses it.
import pandas  # noqa: F401

import bellows_client as bc
from bellows_client._proto.bellows.v1 import runs_pb2


def rows(c: bc.Client, run: int, every: int) -> tuple[int, float]:
    """Decodes RunSample rows field by field, as a client without columns would."""
    t0 = time.perf_counter()
    cols: dict[str, list[Any]] = {}
    n = 0
    req = runs_pb2.ReadRunRequest(run_id=run, every=every)
    for m in c._runs.ReadRun(req, metadata=c._metadata):
        for s in m.samples:
            n += 1
            for f, v in s.ListFields():
                cols.setdefault(f.name, []).append(v if isinstance(v, (int, float, str)) else list(v))
    return n, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--address", required=True)
    ap.add_argument("--run", type=int, required=True)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--stream-s", type=float, default=10.0)
    args = ap.parse_args()
    out: dict[str, Any] = {}
    with bc.Client(args.address, timeout_s=120) as c:
        rates, cpu_us = [], []
        for _ in range(args.rounds):
            t0, cpu0 = time.perf_counter(), time.process_time()
            df = c.runs.read(args.run)
            dt = time.perf_counter() - t0
            rates.append(len(df) / dt)
            cpu_us.append(1e6 * (time.process_time() - cpu0) / len(df))
            out["read_samples"] = len(df)
            out["read_columns"] = len(df.columns)
            del df
        out["read_samples_per_s"] = rates
        out["read_client_cpu_us_per_sample"] = cpu_us
        n, dt = rows(c, args.run, 6)
        out["rows_samples_per_s"] = n / dt
        # Stream: settle for a second, then measure.
        stream = c.stream_poses("joint0", policy="queue", queue_depth=10_000)
        t_settle = time.monotonic() + 1.0
        for _ in stream:
            if time.monotonic() >= t_settle:
                break
        received = missed = gaps = 0
        first = last = None
        cpu0, t0 = time.process_time(), time.monotonic()
        for item in stream:
            if isinstance(item, bc.Gap):
                gaps += 1
                continue
            received += 1
            missed += item.missed
            first = item.sequence if first is None else first
            last = item.sequence
            if time.monotonic() - t0 >= args.stream_s:
                break
        wall = time.monotonic() - t0
        cpu = time.process_time() - cpu0
        out["stream_received_per_s"] = received / wall
        out["stream_produced_per_s"] = (last - first + 1) / wall if first is not None and last is not None else 0.0
        out["stream_missed"] = missed
        out["stream_gaps"] = gaps
        out["stream_cpu_fraction_of_core"] = cpu / wall
        out["stream_headroom_fraction_of_core"] = 1.0 - cpu / wall
    print(json.dumps(out))


if __name__ == "__main__":
    main()
