"""What compensated positions (`Scene(compensated_positions=True)`) buy in float32, and
what they cost: float32, compensated float32 and float64 side by side.

1. Static pairs: unit grains touching with overlap delta at |x| ~ X (X + U(0, 1) d along x,
   16 pairs), Hooke k_n = 2e5, no gravity: the largest relative error of the normal force
   (init_state's initial forces) against k_n delta of the float64 inputs.
2. Slow motion: free grains at |x| ~ X moving along x at v, dt = 1e-4, 2000 steps: the
   largest relative error of the velocity the positions realise ((x_end - x_0)/t, with
   x the exact position: position + residual where compensated).
3. Cost: rough-base chute piles of 10 x 5 d, h = 16 (the bench_ensemble workload's taller
   member) and 20 x 10 d, h = 20 (the CLI's default chute), reference grain, dt = 1e-4,
   4000 steps per timing through `jaxdem.run`, the three precisions alternating in one
   process for --rounds rounds: median particle-steps/s
   (mobile grains x steps / s); the pile is built in float64 and settled for 20,000
   steps only (the timing does not need a settled pile), then cast to each precision.
The chute-mean comparison against LAMMPS is `python experiments/vs_lammps.py --same-pile 8`
(its table has a compensated float32 column); the kinetic-energy floor of a settling
pile is experiments/precision_floor.py.

Writes experiments/results/compensated_positions.{json,md}.

Run: python experiments/compensated_positions.py [--results DIR] [--rounds 7]   (~6 min)
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import as_precision, machine_info, machine_lines, results_path, table, write_json, write_text  # noqa: E402

import jaxdem as jd  # noqa: E402
from jaxdem import io  # noqa: E402
from jaxdem.scenes import chute as CH  # noqa: E402

K_N = 2e5
XS = (1.0, 10.0, 40.0, 100.0, 1000.0)
OVERLAPS = (1e-5, 1e-4)
SPEEDS = (0.01, 0.001)
PAIRS, SLOW_STEPS, SLOW_DT = 16, 2000, 1e-4
PRECISIONS = (("float32", jnp.float32, False), ("float32 compensated", jnp.float32, True),
              ("float64", jnp.float64, False))


def pair_force_error(X, delta, dtype, compensated, rng):
    x0 = X + rng.uniform(0.0, 1.0, PAIRS)
    pos = np.zeros((2 * PAIRS, 3))
    pos[0::2, 0], pos[1::2, 0] = x0, x0 + 1.0 - delta
    pos[:, 1] = np.repeat(3.0 * np.arange(PAIRS), 2)
    exact = 1.0 - (pos[1::2, 0] - pos[0::2, 0])
    scene = jd.Scene(box=(2 * X + 10, 3.0 * PAIRS + 10, 10.0), boundary="free", friction=False,
                     neighbor_method="all_pairs", compensated_positions=compensated)
    params = jd.make_params(scene, k_n=K_N, gamma_n=0.0, gravity=(0, 0, 0), dtype=dtype)
    state = jd.init_state(scene, params, pos, 0.5, dtype=dtype)
    f = -np.asarray(state.force, np.float64)[0::2, 0]
    return float(np.max(np.abs(f - K_N * exact) / (K_N * exact)))


def slow_velocity_error(X, v, dtype, compensated, rng):
    pos = np.zeros((8, 3))
    pos[:, 0] = X + rng.uniform(0.0, 1.0, 8)
    pos[:, 1] = 3.0 * np.arange(8)
    vel = np.zeros_like(pos)
    vel[:, 0] = v
    scene = jd.Scene(box=(2 * X + 10, 40.0, 10.0), boundary="free", friction=False, neighbor_method="all_pairs",
                     compensated_positions=compensated)
    params = jd.make_params(scene, k_n=K_N, gamma_n=0.0, gravity=(0, 0, 0), dt=SLOW_DT, dtype=dtype)
    state = jd.init_state(scene, params, pos, 0.5, velocity=vel, dtype=dtype)
    final, _ = jd.rollout(scene, params, state, SLOW_STEPS)
    realised = (io.exact_position(final)[:, 0] - pos[:, 0]) / (SLOW_STEPS * SLOW_DT)
    return float(np.max(np.abs(realised - v) / v))


PILES = (("10 x 5 d, h = 16", dict(lx=10.0, ly=5.0, height=16.0)),
         ("20 x 10 d, h = 20", dict(lx=20.0, ly=10.0, height=20.0)))


def cost(rounds, geometry):
    """Median particle-steps/s of the three precisions on one pile (built in float64, cast;
    compensated: the float64 positions' rounding kept as the residual), alternating."""
    c = CH.build(CH.ChuteConfig(theta=24.0, **geometry), settle_steps=20_000, dtype=jnp.float64)
    runs = {}
    for name, dtype, compensated in PRECISIONS:
        scene, params, state = as_precision(c.scene, c.params, c.state, dtype, compensated)
        state, _, _ = jd.run(scene, params, state, 4000, chunk=2000)  # compiles; flows a little
        jax.block_until_ready(state.position)
        runs[name] = (scene, params, state)
    n_mobile = int(np.sum(~np.asarray(c.state.frozen)))
    times = {name: [] for name in runs}
    for r in range(rounds):
        for name in (list(runs) if r % 2 == 0 else list(runs)[::-1]):
            scene, params, state = runs[name]
            t = time.perf_counter()
            out, _, _ = jd.run(scene, params, state, 4000, chunk=2000)
            jax.block_until_ready(out.position)
            times[name].append(time.perf_counter() - t)
    return dict(n_mobile=n_mobile, steps=4000, rounds=rounds, times=times,
                rate={k: n_mobile * 4000 / float(np.median(v)) for k, v in times.items()})


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default=None, help="folder for the results (default experiments/results)")
    ap.add_argument("--rounds", type=int, default=7, help="timing rounds (>= 1)")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    machine = machine_info()
    rng = np.random.default_rng(0)
    pairs = {(X, d): {name: pair_force_error(X, d, dt, comp, rng) for name, dt, comp in PRECISIONS}
             for d in OVERLAPS for X in XS}
    slow = {(X, v): {name: slow_velocity_error(X, v, dt, comp, rng) for name, dt, comp in PRECISIONS}
            for v in SPEEDS for X in XS}
    print("pairs and slow motion done", flush=True)
    timing = {label: cost(args.rounds, geometry) for label, geometry in PILES}
    names = [name for name, _, _ in PRECISIONS]
    write_json(results_path("compensated_positions.json", args.results),
               dict(machine=machine, k_n=K_N, pairs=[dict(x=X, overlap=d, **e) for (X, d), e in pairs.items()],
                    slow=[dict(x=X, v=v, **e) for (X, v), e in slow.items()], cost=timing))
    pct = lambda e: f"{100 * e:.2g}%"
    lines = ["# Compensated float32 positions: accuracy and cost", "",
             "`python experiments/compensated_positions.py` regenerates this file (settings in its docstring). "
             "float32 stores a position to ulp(|x|) (1.9e-6 d at 16-32 d, 7.6e-6 d at 64-128 d); "
             "`Scene(compensated_positions=True)` (CLI `--compensated-positions`) keeps each position's rounding "
             "error and adds it back to branch vectors and wall heights.", "",
             *machine_lines(machine), "",
             f"Static pairs: largest relative error of the normal force over {PAIRS} pairs at |x| ~ X (d):", ""]
    lines += table(["overlap (d)", "X (d)"] + names,
                   [[f"{d:g}", f"{X:g}"] + [pct(pairs[X, d][n]) for n in names] for d in OVERLAPS for X in XS])
    lines += ["", f"Slow motion: largest relative error of the velocity realised over {SLOW_STEPS} steps of dt = "
              f"{SLOW_DT:g} (8 grains):", ""]
    lines += table(["v (d/tau)", "X (d)"] + names,
                   [[f"{v:g}", f"{X:g}"] + [pct(slow[X, v][n]) for n in names] for v in SPEEDS for X in XS])
    lines += ["", "Cost: chute piles (rough base, reference grain, dt = 1e-4), 4000 steps per timing, "
              f"{args.rounds} rounds with the precisions alternating; one process on the machine above (other "
              "load: its load average).", ""]
    rows = []
    for label, t in timing.items():
        rate = t["rate"]
        rows += [[f"{label} ({t['n_mobile']} grains)", n, f"{rate[n] / 1e6:.3f}", f"{rate['float32'] / rate[n]:.3f}",
                  ", ".join(f"{x:.3f}" for x in t["times"][n])] for n in names]
    lines += table(["pile", "precision", "M particle-steps/s (median)", "time / float32", "timings (s)"], rows)
    lines.append("")
    text = "\n".join(lines)
    write_text(results_path("compensated_positions.md", args.results), text)
    print(text)


if __name__ == "__main__":
    main()
