"""A/B of one bench_step.py row between a git revision (A) and this tree (B), the runs
alternating A, B, A, B, ... in one invocation, so both see the same machine.

Each run is `experiments/bench_step.py --sizes N --dtypes DTYPE --models MODEL
--no-lammps` from its own tree (A: a temporary `git worktree` of --ref; B: this
checkout), in a fresh process with PYTHONPATH at that tree, sharing the pack cache.
Rounds alternate the order (A, B then B, A). Reports each run's M particle-steps/s (mean
over its quiet timed chunks, as the bench) and the medians of A and B.

Run: python experiments/ab_step.py --ref main --rounds 3
Writes experiments/results/ab_step.md (+ .json).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import CACHE, ab_order, git, results_path, table, worktree_of, write_json, write_text  # noqa: E402


def one_run(tree, args, out_dir, label):
    out = os.path.join(out_dir, f"{label}.md")
    cmd = [sys.executable, os.path.join(tree, "experiments", "bench_step.py"), "--sizes", str(args.n), "--dtypes",
           args.dtype, "--models", args.model, "--no-lammps", "--out", out, "--cache", args.cache]
    env = dict(os.environ, PYTHONPATH=tree)
    subprocess.run(cmd, cwd=tree, env=env, check=True, capture_output=True, text=True)
    with open(os.path.splitext(out)[0] + ".json") as f:
        row = json.load(f)["jaxdem"][0]
    return dict(label=label, psteps_per_s=row["psteps_per_s"], other_load=row["other_load"],
                chunks=[args.n * row["chunk"] / t for t in row["chunk_s"]])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref", default="main", help="git revision of A")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--model", default="history")
    ap.add_argument("--cache", default=CACHE)
    ap.add_argument("--out", default=results_path("ab_step.md"), help="the report (.md; the .json beside it)")
    args = ap.parse_args(argv)
    a_rev, b_rev = git("rev-parse", "--short", args.ref), git("rev-parse", "--short", "HEAD")
    dirty = bool(git("status", "--porcelain", "--", "jaxdem"))
    runs = []
    with tempfile.TemporaryDirectory() as tmp, worktree_of(args.ref) as tree_a:
        for r in range(args.rounds):
            for label, tree in ab_order(r, tree_a):
                res = one_run(tree, args, tmp, f"{label}{r}")
                runs.append(res)
                print(f"{label} round {r}: {res['psteps_per_s'] / 1e6:.3f} M p-steps/s "
                      f"(other load {res['other_load']:.2f} cores)", flush=True)
    med = {s: float(np.median([x["psteps_per_s"] for x in runs if x["label"].startswith(s)])) for s in "AB"}
    lines = [f"# A/B of the bench row N = {args.n} {args.dtype} {args.model} (`experiments/ab_step.py`)", "",
             f"A: git {a_rev} ({args.ref}); B: git {b_rev}{' + uncommitted changes in jaxdem/' if dirty else ''}; "
             f"{args.rounds} rounds, A, B then B, A. M particle-steps/s per run (other load: cores other "
             "processes kept busy):", ""]
    rows = []
    for r in range(args.rounds):
        a, b = sorted(runs[2 * r:2 * r + 2], key=lambda x: x["label"])
        rows.append([r] + [f"{x['psteps_per_s'] / 1e6:.3f} ({x['other_load']:.2f})" for x in (a, b)])
    lines += table(["round", "A", "B"], rows)
    lines += ["", f"median: A {med['A'] / 1e6:.3f}, B {med['B'] / 1e6:.3f} M p-steps/s; "
                  f"B/A = {med['B'] / med['A']:.3f}"]
    print(write_text(args.out, "\n".join(lines) + "\n"))
    write_json(os.path.splitext(args.out)[0] + ".json", dict(a=a_rev, b=b_rev, runs=runs, median=med))


if __name__ == "__main__":
    main()
