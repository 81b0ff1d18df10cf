"""Redraws the paper's Fig. 12 from recorded runs: the reference trajectory
(dashed black) and the joint's orientation as the IMU recorded it, under
inductance feedback (blue) and, given a second run, under IMU feedback (red).

    python examples/python/plot_run.py RUN [--imu-run RUN] [--out fig12.png]
        [--server 127.0.0.1:50051] [--seconds 50]

Needs matplotlib and pandas (pip install 'bellows-client[pandas]' matplotlib).
"""

from __future__ import annotations

import argparse
from typing import Any

import matplotlib
import numpy as np

from bellows_client import Client


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=int, help="a run under inductance feedback")
    ap.add_argument("--imu-run", type=int, default=None, help="the same protocol under IMU feedback")
    ap.add_argument("--server", default=None)
    ap.add_argument("--seconds", type=float, default=50.0, help="the early period drawn, as in the paper")
    ap.add_argument("--out", default="fig12.png")
    args = ap.parse_args()
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with Client(args.server) as c:
        runs: list[tuple[str, str, Any]] = [("inductance feedback", "tab:blue", c.runs.read(args.run))]
        if args.imu_run is not None:
            runs.append(("IMU feedback", "tab:red", c.runs.read(args.imu_run)))
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    for ax, axis in zip(axes, ("u", "v"), strict=True):
        ref = runs[0][2]
        early = ref[ref["t_s"] <= args.seconds]
        ax.plot(early["t_s"], np.degrees(early[f"{axis}_setpoint_rad"]), "k--", lw=1.2, label="reference")
        for label, color, df in runs:
            d = df[df["t_s"] <= args.seconds]
            ax.plot(d["t_s"], np.degrees(d[f"{axis}_imu_rad"]), color=color, lw=1.0, label=f"{label} (IMU)")
        ax.set_ylabel(f"{axis} (°)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Tracking the reference (after the paper's Fig. 12)")
    fig.tight_layout()
    fig.savefig(args.out, dpi=100)
    for label, _, df in runs:
        controlled = df[df["u_setpoint_rad"].notna() & df["u_imu_rad"].notna()]
        err = np.degrees(
            np.hypot(
                controlled["u_setpoint_rad"] - controlled["u_imu_rad"],
                controlled["v_setpoint_rad"] - controlled["v_imu_rad"],
            )
        )
        rms = float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")
        print(f"{label}: {len(df)} samples, RMS (u, v) tracking error against the IMU {rms:.2f}°")
    print(f"drawn to {args.out}")


if __name__ == "__main__":
    main()
