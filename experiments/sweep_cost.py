"""Cost per member of a tilt sweep: one compiled ensemble vs the same runs one by one.

Builds one settled chute, then times `run_chute(..., thetas=[...])` against a loop of
single `run_chute` calls at the same angles (each timed after a warm-up call of the
same shape, so compilation is excluded). Writes experiments/results/sweep_cost.md.

    python experiments/sweep_cost.py [--members 4] [--steps 10000] [--height 8] [--results DIR]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from jaxdem.app import chute_run as CR
from jaxdem.scenes import chute as CH

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import RESULTS, machine_info, machine_lines, results_path, table, timed, write_text  # noqa: E402


def warm_timed(fn):
    """(seconds, result) of fn() after a first, compiling call."""
    fn()
    out, seconds = timed(fn)
    return seconds, out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--height", type=float, default=8.0)
    ap.add_argument("--lx", type=float, default=10.5)
    ap.add_argument("--ly", type=float, default=5.25)
    ap.add_argument("--settle-steps", type=int, default=60_000)
    ap.add_argument("--results", default=RESULTS, help="folder for sweep_cost.md")
    args = ap.parse_args()
    machine = machine_info()
    chute = CH.build(CH.ChuteConfig(height=args.height, lx=args.lx, ly=args.ly), settle_steps=args.settle_steps)
    thetas = list(np.linspace(20.0, 28.0, args.members))
    n = int(np.sum(~np.asarray(chute.state.frozen)))
    load0 = os.getloadavg()
    t_ens, _ = warm_timed(lambda: CR.run_chute(chute, args.steps, sample_every=1000, thetas=thetas))
    t_seq = 0.0
    for th in thetas:
        t, _ = warm_timed(lambda th=th: CR.run_chute(CH.tilt(chute, th), args.steps, sample_every=1000))
        t_seq += t
    load1 = os.getloadavg()
    rows = [("ensemble (one compiled call)", t_ens), ("sequential (one call per theta)", t_seq)]
    lines = [f"# Tilt sweep: {args.members} members x {n} flowing grains, {args.steps} steps, "
             f"box {args.lx:g} x {args.ly:g}, h = {args.height:g}", "",
             f"`python experiments/sweep_cost.py`; one JAX device (the ensemble maps its members in one compiled "
             f"call); compilation excluded; load average before the timings {load0[0]:.2f}, after {load1[0]:.2f}.",
             "", *machine_lines(machine), ""]
    lines += table(["run", "wall s", "s per member", "particle-steps/s"],
                   [[name, f"{t:.2f}", f"{t / args.members:.2f}", f"{n * args.steps * args.members / t:.3g}"]
                    for name, t in rows])
    lines += ["", f"ensemble / sequential time: {t_ens / t_seq:.2f}", ""]
    print(write_text(results_path("sweep_cost.md", args.results), "\n".join(lines)))


if __name__ == "__main__":
    main()
