"""Live plot of a joint's bend, u and v of the whole joint, against the IMU.

    python examples/python/follow.py [--server 127.0.0.1:50051] [--joint joint0]
        [--window-s 10] [--seconds S] [--out follow.png]

Needs matplotlib. Without a display (or with --out) it draws off screen and
saves the last frame to --out when --seconds have passed. The stream
resumes by itself if the server restarts; lost poses are reported.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections import deque

import matplotlib

from bellows_client import Client, Gap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", default=None, help="host:port (default: BELLOWS_SERVER, then 127.0.0.1:50051)")
    ap.add_argument("--joint", default="joint0")
    ap.add_argument("--window-s", type=float, default=10.0, help="seconds of history shown")
    ap.add_argument("--rate-hz", type=float, default=100.0, help="poses per second asked for")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until the window closes)")
    ap.add_argument("--out", default=None, help="save the last frame to this PNG")
    args = ap.parse_args()
    headless = args.out is not None or not os.environ.get("DISPLAY")
    if headless:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    history: deque[tuple[float, float, float, float, float]] = deque()
    lines = {}
    for ax, axis in zip(axes, ("u", "v"), strict=True):
        (lines[axis, "est"],) = ax.plot([], [], color="tab:blue", label=f"{axis}, inductance estimate")
        (lines[axis, "imu"],) = ax.plot([], [], color="tab:red", lw=2.5, alpha=0.45, label=f"{axis}, IMU")
        ax.set_ylabel(f"{axis} (°)")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{args.joint}: the whole joint read as one section")
    start = time.monotonic()
    drawn = 0.0
    with Client(args.server) as c:
        for item in c.stream_poses(args.joint, max_rate_hz=args.rate_hz):
            now = time.monotonic() - start
            if isinstance(item, Gap):
                print(f"lost poses {item.first_sequence}..{item.last_sequence}: {item.reason}")
                continue
            imu = item.imu
            history.append(
                (
                    now,
                    item.overall.u_deg,
                    item.overall.v_deg,
                    imu.u_deg if imu else math.nan,
                    imu.v_deg if imu else math.nan,
                )
            )
            while history and history[0][0] < now - args.window_s:
                history.popleft()
            if now - drawn >= 0.05:  # 20 frames a second is plenty for a person
                drawn = now
                t = [h[0] for h in history]
                for i, axis in enumerate(("u", "v")):
                    lines[axis, "est"].set_data(t, [h[1 + i] for h in history])
                    lines[axis, "imu"].set_data(t, [h[3 + i] for h in history])
                for ax in axes:
                    ax.relim()
                    ax.autoscale_view()
                if not headless:
                    if not plt.fignum_exists(fig.number):
                        break
                    plt.pause(0.001)
            if args.seconds and now >= args.seconds:
                break
    if args.out:
        fig.savefig(args.out, dpi=100)
        print(f"{len(history)} poses drawn to {args.out}")


if __name__ == "__main__":
    main()
