"""Captures a calibration on the joint (the paper's Section IV-A), fits it,
and activates it if its holdout error is acceptable, with a progress bar
(tqdm's if installed, a line of text otherwise).

    python examples/python/calibrate.py [--duration-s 60] [--verify-s 15]
        [--max-rmse-deg 3] [--server 127.0.0.1:50051] [--joint joint0]

Needs an admin token on a server with tokens (BELLOWS_TOKEN).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from bellows_client import CaptureProgress, Client


class Bar:
    """tqdm when installed, otherwise a percentage on one line."""

    def __init__(self) -> None:
        self.tqdm: Any = None
        try:
            from tqdm import tqdm

            self.tqdm = tqdm(total=1000, unit="‰", bar_format="{l_bar}{bar}| {elapsed} {postfix}")
        except ImportError:
            pass
        self.last = -1

    def __call__(self, p: CaptureProgress) -> None:
        done = round(p.fraction * 1000)
        if self.tqdm is not None:
            self.tqdm.update(max(done - self.tqdm.n, 0))
            self.tqdm.set_postfix_str(f"{p.phase}, {p.samples} samples")
        elif done // 10 != self.last:
            self.last = done // 10
            print(f"\r{p.phase:>8} {done / 10:5.1f} %  {p.samples} samples", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.tqdm is not None:
            self.tqdm.close()
        else:
            print(file=sys.stderr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", default=None)
    ap.add_argument("--joint", default="joint0")
    ap.add_argument("--duration-s", type=float, default=60.0, help="the fitting sequence")
    ap.add_argument("--verify-s", type=float, default=None, help="the verification sequence (a quarter by default)")
    ap.add_argument("--hold-s", type=float, default=None, help="how long each ΔP pair is held (1.5 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-rmse-deg", type=float, default=3.0, help="activate only below this holdout RMSE")
    args = ap.parse_args()
    with Client(args.server) as c:
        bar = Bar()
        try:
            r = c.calibrations.capture(
                args.duration_s,
                verify_s=args.verify_s,
                hold_s=args.hold_s,
                seed=args.seed,
                joint=args.joint,
                progress=bar,
            )
        finally:
            bar.close()
        rep = r.report
        print(f"version {r.info.version} from run {r.run_id}: {rep.fit_samples} samples fitted,", end=" ")
        print(f"{rep.holdout_samples} held out")
        print(f"  two-variable (15 terms) {rep.two_variable_rmse_deg:.2f}°,", end=" ")
        print(f"degree 3 {rep.two_variable_degree3_rmse_deg:.2f}°")
        print(f"  one-variable {rep.one_variable_rmse_deg:.2f}° (holdout orientation RMSE, Table III)")
        if rep.two_variable_rmse_deg <= args.max_rmse_deg:
            c.calibrations.activate(r.info.version, joint=args.joint, force=True)
            print(f"activated version {r.info.version}")
        else:
            print(f"not activated: {rep.two_variable_rmse_deg:.2f}° is above {args.max_rmse_deg}°")
            sys.exit(2)


if __name__ == "__main__":
    main()
