"""Cost per member of a tilt sweep: one compiled ensemble vs the same runs one by one.

Builds one settled chute, then times `run_chute(..., thetas=[...])` against a loop of
single `run_chute` calls at the same angles (each timed after a warm-up call of the
same shape, so compilation is excluded). Writes experiments/results/sweep_cost.md.

    python experiments/sweep_cost.py [--members 4] [--steps 10000] [--height 8]
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from jaxdem.scenes import chute as CH

from jaxdem.app import chute_run as CR

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def timed(fn):
    fn()  # compile
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--height", type=float, default=8.0)
    ap.add_argument("--lx", type=float, default=10.5)
    ap.add_argument("--ly", type=float, default=5.25)
    args = ap.parse_args()
    chute = CH.build(CH.ChuteConfig(height=args.height, lx=args.lx, ly=args.ly), settle_steps=60_000)
    thetas = list(np.linspace(20.0, 28.0, args.members))
    n = int(np.sum(~np.asarray(chute.state.frozen)))
    load0 = os.getloadavg()
    t_ens, res = timed(lambda: CR.run_chute(chute, args.steps, sample_every=1000, thetas=thetas))
    t_seq = 0.0
    for th in thetas:
        t, single = timed(lambda th=th: CR.run_chute(CH.tilt(chute, th), args.steps, sample_every=1000))
        t_seq += t
    load1 = os.getloadavg()
    rows = [("ensemble (one compiled call)", t_ens), ("sequential (one call per theta)", t_seq)]
    lines = [f"# Tilt sweep: {args.members} members x {n} flowing grains, {args.steps} steps, "
             f"box {args.lx:g} x {args.ly:g}, h = {args.height:g}", "",
             f"Machine: {platform.machine()}, {os.cpu_count()} cores; load average before {load0[0]:.2f}, "
             f"after {load1[0]:.2f} (`python experiments/sweep_cost.py`). Compilation excluded.", "",
             "| run | wall s | s per member | particle-steps/s |", "|---|---|---|---|"]
    for name, t in rows:
        lines.append(f"| {name} | {t:.2f} | {t / args.members:.2f} | {n * args.steps * args.members / t:.3g} |")
    lines += ["", f"ensemble / sequential time: {t_ens / t_seq:.2f}", ""]
    text = "\n".join(lines)
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, "sweep_cost.md"), "w") as f:
        f.write(text)
    print(text)


if __name__ == "__main__":
    main()
