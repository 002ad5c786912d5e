"""A/B of the chute step between a git revision (A) and this tree (B), on the chute runs
users wait for, the runs alternating A, B, A, B, ... in one invocation.

Workloads (float32, friction, nothing observed):
  quickstart: the quickstart's pile (`jaxdem chute --preset small`: theta 23.5 deg,
    h 10, 10 x 5 d, rough base, monodisperse, dt 2e-4), built by `chute.build`;
  poly: the same pile with polydispersity 0.1;
  h10, h16: bench_ensemble.py's members (its data files, flowing piles at 25 deg,
    dt 1e-4; skipped where bench_ensemble.py has not written them);
  fit: the chute of the flow-rule studies (flow_rule_fit.py, flow_rule_gradients.py:
    10 x 5 d, h 10, rough base, polydispersity 0.15, k_n 2e4, gamma_n 50, dt 6.25e-4,
    theta 24 deg), built and settled by `chute.build` (100,000 steps at most).
Each run is this script's worker in a fresh process with PYTHONPATH at its tree (A: a
temporary `git worktree` of --ref; B: this checkout); the worker uses public API only,
so one script measures both. It runs --warm steps (compile, neighbour-list growth),
then times --steps steps of `jaxdem.run` (chunks of 1000) and reports ms per step and
M mobile particle-steps/s, with the cores other processes kept busy meanwhile.

Run: python experiments/ab_chute.py --ref main --rounds 2
Writes experiments/results/ab_chute.md (+ .json).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_ensemble import data_path  # noqa: E402
from harness import (LoadMeter, ab_order, git, machine_info, machine_lines, results_path, table,  # noqa: E402
                     worktree_of, write_json, write_text)

WORKLOADS = ("quickstart", "poly", "h10", "h16", "fit")
MEMBERS = {"h10": 10, "h16": 16}  # bench_ensemble.py's heights


def _chute(workload):
    import warnings

    from jaxdem.scenes import chute as CH
    if workload in ("quickstart", "poly"):
        config = CH.ChuteConfig(theta=23.5, height=10.0, lx=10.0, ly=5.0,
                                polydispersity=0.1 if workload == "poly" else 0.0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return CH.build(config, dt=2e-4)
    if workload == "fit":
        config = CH.ChuteConfig(theta=24.0, height=10.0, lx=10.0, ly=5.0, polydispersity=0.15)
        return CH.build(config, k_n=2e4, gamma_n=50.0, dt=6.25e-4)
    return CH.from_lammps_data(data_path(MEMBERS[workload]), frozen_type=2, theta=25.0)


def worker(workload, warm, steps):
    import jax

    import jaxdem
    c = _chute(workload)
    state, _, grown_warm = jaxdem.run(c.scene, c.params, c.state, warm, chunk=1000)
    jax.block_until_ready(state.position)
    meter = LoadMeter()
    t0 = time.perf_counter()
    state, _, grown = jaxdem.run(c.scene, c.params, state, steps, chunk=1000)
    jax.block_until_ready(state.position)
    wall = time.perf_counter() - t0
    mobile = int(np.sum(~np.asarray(state.frozen)))
    return dict(workload=workload, ms_per_step=1e3 * wall / steps, psteps_per_s=mobile * steps / wall,
                n=int(state.position.shape[0]), mobile=mobile, other_load=meter.foreign_cores(),
                grown_warm=grown_warm, grown_timed=grown, slots=int(state.neighbor.idx.shape[1]),
                listed=int(np.sum(np.asarray(state.neighbor.idx) < state.position.shape[0])))


def one_run(tree, workload, args):
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", workload, "--warm", str(args.warm),
           "--steps", str(args.steps)]
    env = dict(os.environ, PYTHONPATH=tree)
    out = subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref", default="main", help="git revision of A")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=WORKLOADS)
    ap.add_argument("--warm", type=int, default=10_000, help="steps before timing (>= 1000)")
    ap.add_argument("--steps", type=int, default=20_000, help="timed steps (a multiple of 1000)")
    ap.add_argument("--out", default=results_path("ab_chute.md"), help="the report (.md; the .json beside it)")
    ap.add_argument("--worker", choices=WORKLOADS, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.warm < 1000 or args.warm % 1000 or args.steps < 1000 or args.steps % 1000:
        ap.error("--warm and --steps must be positive multiples of 1000")
    if args.worker:
        print(json.dumps(worker(args.worker, args.warm, args.steps)))
        return
    workloads = [w for w in args.workloads if w not in MEMBERS or os.path.exists(data_path(MEMBERS[w]))]
    skipped = sorted(set(args.workloads) - set(workloads))
    if skipped:
        print(f"skipped {', '.join(skipped)}: no data file {data_path(MEMBERS[skipped[0]])} "
              "(run experiments/bench_ensemble.py)")
    a_rev, b_rev = git("rev-parse", "--short", args.ref), git("rev-parse", "--short", "HEAD")
    dirty = bool(git("status", "--porcelain", "--", "jaxdem"))
    machine = machine_info()
    runs = []
    with worktree_of(args.ref) as tree_a:
        for r in range(args.rounds):
            for w in workloads:
                for label, tree in ab_order(r, tree_a):
                    res = dict(one_run(tree, w, args), side=label, round=r)
                    runs.append(res)
                    print(f"{w} {label} round {r}: {res['ms_per_step']:.4f} ms/step, "
                          f"{res['psteps_per_s'] / 1e6:.3f} M p-steps/s (other load {res['other_load']:.2f} "
                          f"cores; grown {res['grown_warm']} + {res['grown_timed']})", flush=True)
    lines = ["# A/B of the chute step (`experiments/ab_chute.py`)", "", *machine_lines(machine), "",
             f"A: git {a_rev} ({args.ref}); B: git {b_rev}{' + uncommitted changes in jaxdem/' if dirty else ''}; "
             f"{args.rounds} rounds (A, B then B, A); per run {args.warm} steps untimed, then {args.steps} timed. "
             "ms per step (other load: cores other processes kept busy):", ""]
    rows = []
    for w in workloads:
        mine = [x for x in runs if x["workload"] == w]
        med = {s: float(np.median([x["ms_per_step"] for x in mine if x["side"] == s])) for s in "AB"}
        b = next(x for x in mine if x["side"] == "B")
        each = {s: ", ".join(f"{x['ms_per_step']:.4f} ({x['other_load']:.2f})" for x in mine if x["side"] == s)
                for s in "AB"}
        rows.append([w, f"{b['n']} ({b['mobile']})", f"{b['listed']} / {b['slots'] * b['n']} (K = {b['slots']})",
                     each["A"], each["B"], f"{med['A'] / med['B']:.2f}"])
    lines += table(["workload", "grains (mobile)", "listed pairs / slots (B)", "A ms/step", "B ms/step",
                    "A/B (medians)"], rows)
    write_text(args.out, "\n".join(lines) + "\n")
    write_json(os.path.splitext(args.out)[0] + ".json", dict(machine=machine, ref=a_rev, head=b_rev, dirty=dirty,
                                                             args=vars(args), runs=runs))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
