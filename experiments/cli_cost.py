"""What the `jaxdem` command costs before it does any work, and the quickstart's run.

Times (wall, best of --reps fresh processes) `jaxdem --help`, an argument error, a range
error, a missing --out directory (none imports jax), the time-step refusal (imports jax,
not the engine), and the import of the engine a real command pays (`import
jaxdem.scenes.chute`: jax, jax-md, the package); with --quickstart also the README's quickstart
command in a temporary directory (its wall time, regime and regime_reason). Writes
experiments/results/cli_cost.md and .json.

    python experiments/cli_cost.py [--reps 3] [--quickstart] [--results DIR]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import RESULTS, machine_info, machine_lines, results_path, table, write_json, write_text  # noqa: E402

JAXDEM = os.path.join(os.path.dirname(sys.executable), "jaxdem")
QUICKSTART = ["chute", "--preset", "small", "--plot", "--json"]
CASES = [  # (label, command line, expected exit status)
    ("jaxdem --help", [JAXDEM, "--help"], 0),
    ("jaxdem chute --help", [JAXDEM, "chute", "--help"], 0),
    ("argument error (jaxdem chute --bogus)", [JAXDEM, "chute", "--bogus"], 2),
    ("range error (jaxdem chute --mu -1)", [JAXDEM, "chute", "--mu", "-1"], 2),
    ("missing --out directory", [JAXDEM, "chute", "--out", "/no/such/dir/x.h5"], 2),
    ("time-step refusal (jaxdem chute --dt 1)", [JAXDEM, "chute", "--dt", "1", "--out", "/tmp/x.h5"], 2),
    ("engine import (python -c 'import jaxdem.scenes.chute')", [sys.executable, "-c", "import jaxdem.scenes.chute"],
     0),
]


def run_timed(cmd, cwd=None):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    return time.perf_counter() - t0, p


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quickstart", action="store_true", help="also run the README's quickstart command")
    ap.add_argument("--results", default=RESULTS, help="folder for cli_cost.{md,json}")
    args = ap.parse_args()
    machine = machine_info()
    rows = []
    for label, cmd, code in CASES:
        times = []
        for _ in range(args.reps):
            t, p = run_timed(cmd)
            assert p.returncode == code, (label, p.returncode, p.stderr[-500:])
            times.append(t)
        rows.append(dict(case=label, best_s=min(times), worst_s=max(times)))
        print(f"{label}: {min(times):.3f} s (worst {max(times):.3f})", flush=True)
    out = dict(rows=rows, reps=args.reps, machine=machine)
    if args.quickstart:
        with tempfile.TemporaryDirectory() as tmp:
            t, p = run_timed([JAXDEM, *QUICKSTART], cwd=tmp)
            assert p.returncode == 0, p.stderr[-2000:]
            res = json.loads(p.stdout.strip().splitlines()[-1])
        warnings = [line for line in p.stderr.splitlines() if "warning:" in line]
        out["quickstart"] = dict(command="jaxdem " + " ".join(QUICKSTART), wall_s=t, load_average_end=os.getloadavg(),
                                 warnings=warnings, **{k: res[k] for k in (
                                     "regime", "regime_reason", "mean_vx", "stress_ratio", "inertia", "h",
                                     "phi_bulk", "flow_time", "settled", "particle_steps_per_s", "n_grains")})
        print(json.dumps(out["quickstart"], indent=1))
    write_json(results_path("cli_cost.json", args.results), out)
    lines = ["# Cost of the `jaxdem` command before it works, and the quickstart", "",
             f"`python experiments/cli_cost.py{' --quickstart' if args.quickstart else ''}`; wall time of fresh "
             f"processes, best (worst) of {args.reps}.", "", *machine_lines(machine), ""]
    lines += table(["case", "best s", "worst s"], [[r["case"], f"{r['best_s']:.3f}", f"{r['worst_s']:.3f}"]
                                                   for r in rows])
    if args.quickstart:
        q = out["quickstart"]
        lines += ["", f"Quickstart `{q['command']}`: {q['wall_s']:.0f} s wall (load average at the end "
                      f"{q['load_average_end'][0]:.2f}); regime **{q['regime']}**: {q['regime_reason']}; "
                      f"<v_x> = {q['mean_vx']:.3g} d/tau, -sigma_xz/sigma_zz = {q['stress_ratio']:.4g}, "
                      f"inertia term {q['inertia']:.2g}, h = {q['h']:.3g} d, phi_bulk = {q['phi_bulk']:.3f}, "
                      f"{q['flow_time']:.0f} tau of flow, settled: {q['settled']}, "
                      f"{q['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s ({q['n_grains']} grains)."]
        lines += [f"- {w}" for w in q["warnings"]]
    write_text(results_path("cli_cost.md", args.results), "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
