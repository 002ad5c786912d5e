"""A packing settled under gravity side by side with LAMMPS, from the same start.

The all-at-once fill of `jaxdem pack` (a loose jittered lattice, phi ~ 0.45) of N = 1000
unit grains in a periodic 8 x 8 d box over a flat floor, written as a LAMMPS data file
(`io.write_lammps_data`), then settled for the same 150,000 steps (15 tau) by both
codes: the Silbert grain (Hooke k_n = 2e5, gamma_n = 50, k_t = 2/7 k_n, gamma_t = 0,
mu = 0.5, dt = 1e-4) with gravity (0, 0, -1). LAMMPS: `pair_style gran/hooke/history`,
`fix wall/gran hooke/history ... zplane 0 NULL`, `fix nve/sphere`, `fix gravity`;
jaxdem: the same law with `integrator="lammps"` (LAMMPS's velocity Verlet), float64.
Both final states are measured by the same code (`scenes.container.measure`: bulk phi,
coordination with and without rattlers, rattler fraction, translational kinetic energy
per grain; and z from the contacts deeper than 1e-7, 1e-6 and 1e-5 d, to see whether a
difference sits in barely touching pairs: the top grain's weight alone is an overlap of
5e-6 d); the LAMMPS state is read back from its dump (`io.read_lammps_dump`; written
with 17 significant digits: LAMMPS's default 6 would move grains by 1e-4 d, more than
the overlaps of a settled pile, and the contacts counted would be wrong) with zero
contact history, so its plastic fraction is not comparable and not shown. The
trajectories are chaotic, so the comparison is statistical: several fills (seeds) per
code, each code's mean and spread next to each other.

Before the chaos: `--trajectory` runs both codes from the first fill for 2,000, 5,000,
10,000 and 20,000 steps (the floor contacts start at ~3,000) and compares every grain's
position, velocity and spin; does the same from that fill compacted (`late_trajectory`:
its state after 10 tau restarted in both codes); and checks the measuring path of the
LAMMPS side on a jaxdem state (`dump_round_trip`)
(experiments/results/vs_lammps_pack_trajectory.md).

Writes experiments/results/vs_lammps_pack.{json,md}. Without `lmp` it says so and stops.

Run: python experiments/vs_lammps_pack.py [--seeds 3] [--trajectory] [--results DIR]
(~15 min on 2 cores; --trajectory alone ~5 min)
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxdem as jd  # noqa: E402
from jaxdem import io  # noqa: E402
from jaxdem.scenes import container as P  # noqa: E402
from jaxdem.scenes.packing import translational_energy_per_grain  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import (lammps_hooke_pile, machine_info, machine_lines, results_path, table, write_json,  # noqa: E402
                     write_text)

N, LX, STEPS = 1000, 8.0, 150_000
K_N, GAMMA_N, MU, DT = 2e5, 50.0, 0.5, 1e-4
KEYS = ("phi", "z_mean", "z_mean_no_rattlers", "rattler_fraction")
OVERLAPS = (1e-7, 1e-6, 1e-5)  # d: z also counted from the contacts deeper than these


def lammps_input(steps):
    return lammps_hooke_pile("pack.data", K_N, GAMMA_N, MU) + f"""neighbor 0.1 bin
neigh_modify delay 0 every 1 check yes
fix integrate all nve/sphere
fix g all gravity 1.0 vector 0.0 0.0 -1.0
fix floor all wall/gran hooke/history {K_N!r} NULL {GAMMA_N!r} 0.0 {MU!r} 1 zplane 0.0 NULL
timestep {DT!r}
thermo 10000
run {steps}
write_dump all custom final.dump id type radius x y z vx vy vz omegax omegay omegaz modify sort id format float %.17g
"""


def measured(pack, state, steps):
    """`container.measure` of `state`, and z_deeper: the mean contacts per grain (wall
    contacts counted, rattlers kept) over the contacts whose overlap exceeds each of
    OVERLAPS (from the positions, minimum image in x and y)."""
    ke = translational_energy_per_grain(state)
    settled = ke < pack.threshold
    reason = f"translational kinetic energy per grain {ke:.3g} mg d after {steps} steps"
    out = P.measure(dataclasses.replace(pack, state=state, steps=steps, settled=settled, reason=reason))
    x, r = np.asarray(state.position), np.asarray(state.radius)
    d = x[:, None] - x[None]
    d[..., :2] -= LX * np.round(d[..., :2] / LX)
    overlap = r[:, None] + r[None] - np.sqrt(np.sum(d * d, -1))
    np.fill_diagonal(overlap, -1.0)
    floor = r - x[:, 2]
    out["z_deeper"] = {f"{t:g}": float((np.sum(overlap > t) + np.sum(floor > t)) / N) for t in (0.0, *OVERLAPS)}
    return out


def start_of(seed):
    return P.build(P.PackConfig("box", n=N, lx=LX, ly=LX, seed=seed), k_n=K_N, gamma_n=GAMMA_N, mu=MU, dt=DT,
                   integrator="lammps", max_steps=0, dtype=jax.numpy.float64)


def run_lammps(lmp, start, steps):
    """LAMMPS from `start` for `steps`: (final dump frame, wall seconds)."""
    with tempfile.TemporaryDirectory() as tmp:
        io.write_lammps_data(os.path.join(tmp, "pack.data"), start.state, start.scene)
        with open(os.path.join(tmp, "in.pack"), "w") as f:
            f.write(lammps_input(steps))
        t0 = time.perf_counter()
        proc = subprocess.run([lmp, "-in", "in.pack", "-log", "log.lammps", "-screen", "none"], cwd=tmp,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            log = open(os.path.join(tmp, "log.lammps")).read() if os.path.exists(os.path.join(tmp, "log.lammps")) \
                else ""
            raise RuntimeError(f"LAMMPS failed:\n{log[-2000:]}\n{proc.stderr[-2000:]}")
        return io.read_lammps_dump(os.path.join(tmp, "final.dump"))[-1], wall


def _arrays(frame):
    return tuple(np.column_stack([frame[f"{p}{a}"] for a in "xyz"]) for p in ("", "v", "omega"))


def trajectory(lmp, steps_list=(2000, 5000, 10_000, 20_000)):
    """Largest per-grain differences of position (minimum image), velocity and spin
    after each number of steps, both codes from the first fill."""
    start = start_of(0)
    rows = []
    for steps in steps_list:
        state, _, _ = jd.run(start.scene, start.params, start.state, steps, chunk=steps)
        x, v, w = _arrays(run_lammps(lmp, start, steps)[0])
        dx, dv, dw = _differences(state, x, v, w)
        rows.append(dict(steps=steps, dx=float(dx.max()), dv=float(dv.max()), dw=float(dw.max()),
                         z_min=float(x[:, 2].min())))
    return rows


def _differences(state, x, v, w):
    """Per grain, the largest component of the position (minimum image in x and y),
    velocity and spin differences between a jaxdem state and LAMMPS's x, v, w."""
    dx = np.asarray(state.position) - x
    dx[:, :2] -= LX * np.round(dx[:, :2] / LX)
    return (np.abs(dx).max(axis=1), np.abs(np.asarray(state.velocity) - v).max(axis=1),
            np.abs(np.asarray(state.angular_velocity) - w).max(axis=1))


def late_trajectory(lmp, late=100_000, steps_list=(1000, 2000, 5000)):
    """The same per-grain comparison from a compacted pile: the first fill's jaxdem state
    after `late` steps, restarted in both codes with zero contact history (positions,
    velocities and spins kept; forces recomputed by `init_state`, as LAMMPS's setup does),
    then run for each number of steps. Checks the law in lasting, sliding contacts and
    across neighbour-list rebuilds, which the first 10,000 steps of a falling fill barely
    have."""
    start = start_of(0)
    pile, _, _ = jd.run(start.scene, start.params, start.state, late, chunk=late)
    restart = dataclasses.replace(start, state=_restarted(start, pile.position, pile.velocity, pile.angular_velocity,
                                                          pile.radius))
    rows, state, done = [], restart.state, 0
    for steps in steps_list:
        state, _, _ = jd.run(start.scene, start.params, state, steps - done, chunk=steps - done)
        done = steps
        x, v, w = _arrays(run_lammps(lmp, restart, steps)[0])
        dx, dv, dw = _differences(state, x, v, w)
        rows.append(dict(steps=steps, dx=float(dx.max()), dv=float(dv.max()), dw=float(dw.max()),
                         z_worst=float(x[np.argmax(dv), 2])))
    return rows, translational_energy_per_grain(restart.state)


def dump_round_trip(steps=30_000):
    """The measuring path of the LAMMPS side checked on a jaxdem state: written as a dump
    (`io.write_lammps_dump`), read back and measured as a LAMMPS state is; returns the
    (direct, through the dump) numbers of KEYS."""
    start = start_of(0)
    state, _, _ = jd.run(start.scene, start.params, start.state, steps, chunk=10_000)
    with tempfile.TemporaryDirectory() as tmp:
        io.write_lammps_dump(os.path.join(tmp, "own.dump"), state, start.scene)
        frame = io.read_lammps_dump(os.path.join(tmp, "own.dump"))[-1]
    back = _state_of(start, frame)
    a, b = measured(start, state, steps), measured(start, back, steps)
    return {k: (a[k], b[k]) for k in KEYS}


def _restarted(start, x, v, w, radius):
    """A state of unit grains at x with velocities v and spins w, zero contact history."""
    return jd.init_state(start.scene, start.params, np.asarray(x), np.asarray(radius), mass=np.ones(N),
                         velocity=np.asarray(v), angular_velocity=np.asarray(w), dtype=jax.numpy.float64)


def _state_of(start, frame):
    return _restarted(start, *_arrays(frame), frame["radius"])


def one(seed, lmp):
    start = start_of(seed)
    t0 = time.perf_counter()
    state, _, _ = jd.run(start.scene, start.params, start.state, STEPS, chunk=10_000)
    jax_s = time.perf_counter() - t0
    ours = measured(start, state, STEPS)
    frame, lmp_s = run_lammps(lmp, start, STEPS)
    theirs = measured(start, _state_of(start, frame), STEPS)
    return dict(seed=seed, jaxdem=ours, lammps=theirs, jaxdem_s=jax_s, lammps_s=lmp_s)


def _value(m, k):
    """Quantity k of a measured packing: a `measure` key, "ke" (translational per grain) or
    "z_deeper_<overlap>"."""
    if k == "ke":
        return m["ke_per_grain"]["translational"]
    if k.startswith("z_deeper_"):
        return m["z_deeper"][k[len("z_deeper_"):]]
    return m[k]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="fills per code (>= 2)")
    ap.add_argument("--results", default=None, help="folder for the results (default experiments/results)")
    ap.add_argument("--trajectory", action="store_true", help="only the per-grain comparison of the first steps")
    args = ap.parse_args()
    if args.seeds < 2:
        ap.error("--seeds must be >= 2 (a spread needs two fills)")
    lmp = shutil.which("lmp")
    if lmp is None:
        print("LAMMPS (lmp) not found: nothing to compare (apt-get install lammps)")
        return
    machine = machine_info()
    if args.trajectory:
        rows = trajectory(lmp)
        lines = ["# A packing's first steps against LAMMPS, grain by grain", "",
                 f"The first fill of `experiments/vs_lammps_pack.py` (N = {N}), both codes from the same start; the "
                 "largest difference over the grains after each number of steps (the lowest layer reaches the floor "
                 "after ~3,000). `python experiments/vs_lammps_pack.py --trajectory` regenerates this file.", "",
                 *machine_lines(machine), ""]
        lines += table(["steps", "max |dx| (d)", "max |dv| (d/tau)", "max |dw| (1/tau)", "lowest z (d)"],
                       [[r["steps"], f"{r['dx']:.2g}", f"{r['dv']:.2g}", f"{r['dw']:.2g}", f"{r['z_min']:.4f}"]
                        for r in rows])
        late, ke = late_trajectory(lmp)
        lines += ["", "From a compacted pile: the same fill's jaxdem state after 100,000 steps (10 tau; translational "
                  f"KE per grain {ke:.2g} mg d), restarted in both codes with zero contact history (forces "
                  "recomputed), "
                  "then run on (the height of the grain with the largest velocity difference: the top's last "
                  "collisions):", ""]
        lines += table(["steps", "max |dx| (d)", "max |dv| (d/tau)", "max |dw| (1/tau)", "z of the worst grain (d)"],
                       [[r["steps"], f"{r['dx']:.2g}", f"{r['dv']:.2g}", f"{r['dw']:.2g}", f"{r['z_worst']:.2f}"]
                        for r in late])
        trip = dump_round_trip()
        lines += ["", "The measuring path of the LAMMPS side on a jaxdem state after 30,000 steps (direct / "
                  "written as a dump, read back): " + ", ".join(f"{k} {a!r} / {b!r}" for k, (a, b) in trip.items())
                  + (": identical." if all(a == b for a, b in trip.values()) else ": DIFFERENT.")]
        print(write_text(results_path("vs_lammps_pack_trajectory.md", args.results), "\n".join(lines) + "\n"))
        return
    runs = []
    for seed in range(args.seeds):
        runs.append(one(seed, lmp))
        r = runs[-1]
        print(f"seed {seed}: " + ", ".join(f"{k} {r['jaxdem'][k]:.4f} / {r['lammps'][k]:.4f}" for k in KEYS)
              + f" (jaxdem / LAMMPS; {r['jaxdem_s']:.0f} s / {r['lammps_s']:.0f} s)", flush=True)
    quantities = KEYS + ("ke",) + tuple(f"z_deeper_{t:g}" for t in (0.0, *OVERLAPS))
    stats = {}
    for code in ("jaxdem", "lammps"):
        for k in quantities:
            vals = np.array([_value(r[code], k) for r in runs])
            stats[f"{code}_{k}"] = (float(vals.mean()), float(vals.std(ddof=1)))
    write_json(results_path("vs_lammps_pack.json", args.results),
               dict(machine=machine, n=N, lx=LX, steps=STEPS, material=dict(k_n=K_N, gamma_n=GAMMA_N, mu=MU, dt=DT),
                    runs=runs, stats=stats))
    rows = []
    for k in quantities:
        (mj, sj), (ml, sl) = stats[f"jaxdem_{k}"], stats[f"lammps_{k}"]
        above = sum(_value(r["jaxdem"], k) > _value(r["lammps"], k) for r in runs)
        se = np.sqrt((sj ** 2 + sl ** 2) / args.seeds)
        name = ("translational KE per grain (mg d)" if k == "ke" else
                f"z, contacts with overlap > {k[len('z_deeper_'):]} d (rattlers kept)" if k.startswith("z_deeper_")
                else k)
        rows.append([name, f"{mj:.4g} +- {sj:.2g}", f"{ml:.4g} +- {sl:.2g}", f"{mj - ml:+.2g}", f"{se:.2g}",
                     f"{above} / {len(runs)}"])
    lines = ["# A settled packing against LAMMPS, from the same start", "",
             f"N = {N} unit grains, periodic {LX:g} x {LX:g} d box over a floor, the all-at-once loose fill of "
             f"`jaxdem pack`, {STEPS} steps of dt = {DT:g} (15 tau) in both codes; Hooke k_n = {K_N:g}, "
             f"gamma_n = {GAMMA_N:g}, mu = {MU:g}; {args.seeds} fills (seeds 0..{args.seeds - 1}) per code, "
             "mean +- standard deviation over the fills; both final states measured by "
             "`scenes.container.measure`. `python experiments/vs_lammps_pack.py` regenerates this file.", "",
             *machine_lines(machine), ""]
    lines += table(["quantity", "jaxdem", "LAMMPS", "difference", "its standard error", "fills with jaxdem above"],
                   rows)
    same = all(r[c]["z_deeper"]["0"] == r[c]["z_mean"] for r in runs for c in ("jaxdem", "lammps"))
    lines += ["", "z counted from the positions (overlap > 0) equals `measure`'s z_mean in every fill: "
              + ("yes." if same else "NO.")]
    lines += ["", "Per fill (jaxdem / LAMMPS):", ""]
    lines += table(["seed", *KEYS, "wall s"],
                   [[r["seed"], *(f"{r['jaxdem'][k]:.4f} / {r['lammps'][k]:.4f}" for k in KEYS),
                     f"{r['jaxdem_s']:.0f} / {r['lammps_s']:.0f}"] for r in runs])
    print(write_text(results_path("vs_lammps_pack.md", args.results), "\n".join(lines) + "\n"))


if __name__ == "__main__":
    main()
