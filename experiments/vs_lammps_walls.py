"""A sphere bouncing inside a cylinder (a silo wall) side by side with LAMMPS.

One unit sphere (d = 1, m = 1) inside the vertical cylinder of radius 3 about the z axis,
no gravity, starting at (0.5, -0.5, 2) with v = (3, 1, 0) and spin w_z = 4: oblique
impacts with sliding and sticking, several per tau. Hooke history law k_n = 2e5,
gamma_n = 50, k_t = (2/7) k_n, gamma_t = 0, mu = 0.5, dt = 1e-4, 5 tau.
LAMMPS: `fix wall/gran hooke/history ... zcylinder 3.0`, `fix nve/sphere`;
jaxdem: `CylinderWall((0, 0))` with radius 3, `integrator="lammps"`, float64.
Writes experiments/results/vs_lammps_walls.md; without `lmp` it prints jaxdem's series
only and says so.

Run: python experiments/vs_lammps_walls.py [--results DIR]   (seconds)
"""
from __future__ import annotations

import argparse
import os
import re
import sys

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxdem as jd  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import RESULTS, results_path, run_lammps_thermo, table, write_text  # noqa: E402

STEPS, EVERY = 50_000, 5_000
K_N, GAMMA_N, MU, RADIUS = 2e5, 50.0, 0.5, 3.0
START, VELOCITY, SPIN = (0.5, -0.5, 2.0), (3.0, 1.0, 0.0), (0.0, 0.0, 4.0)
COLUMNS = ("x", "y", "v_x", "v_y", "w_z")


def lammps_input():
    return f"""units lj
atom_style sphere
atom_modify map array
boundary f f f
region box block -4 4 -4 4 0 4
create_box 1 box
create_atoms 1 single {START[0]!r} {START[1]!r} {START[2]!r}
set atom 1 diameter 1.0 density {6.0 / np.pi!r}
velocity all set {VELOCITY[0]!r} {VELOCITY[1]!r} {VELOCITY[2]!r}
set atom 1 omega {SPIN[0]!r} {SPIN[1]!r} {SPIN[2]!r}
pair_style gran/hooke/history {K_N!r} NULL {GAMMA_N!r} 0.0 {MU!r} 1
pair_coeff * *
comm_modify vel yes
fix 1 all nve/sphere
fix 2 all wall/gran hooke/history {K_N!r} NULL {GAMMA_N!r} 0.0 {MU!r} 1 zcylinder {RADIUS!r}
compute om all property/atom omegaz
variable x equal x[1]
variable y equal y[1]
variable v_x equal vx[1]
variable v_y equal vy[1]
variable w_z equal c_om[1]
timestep 1e-4
thermo_style custom step v_x v_y v_v_x v_v_y v_w_z
thermo_modify format float %.15g
thermo {EVERY}
run {STEPS}
"""


def run_lammps():
    out = run_lammps_thermo(lammps_input(), "in.cylinder")
    if out is None:
        return None
    rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+(\s+\S+){5}\s*$", line)]
    table = np.array([[float(v) for v in r] for r in rows])
    return {c: table[:, k + 1] for k, c in enumerate(COLUMNS)}


def run_jaxdem():
    scene = jd.Scene(box=(8.0, 8.0, 4.0), boundary="free", walls=(jd.CylinderWall((0.0, 0.0)),),
                     neighbor_method="all_pairs", integrator="lammps", tangential_damping=False)
    params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, mu=MU, gravity=(0.0, 0.0, 0.0), wall_offset=[RADIUS])
    state = jd.init_state(scene, params, np.array([START]), 0.5, velocity=[VELOCITY], angular_velocity=[SPIN])
    observe = lambda s: (s.position[0, 0], s.position[0, 1], s.velocity[0, 0], s.velocity[0, 1],
                         s.angular_velocity[0, 2])
    _, obs = jd.rollout(scene, params, state, STEPS, observe=observe, observe_every=EVERY)
    first = dict(zip(COLUMNS, (START[0], START[1], VELOCITY[0], VELOCITY[1], SPIN[2])))
    return {c: np.concatenate([[first[c]], np.asarray(v)]) for c, v in zip(COLUMNS, obs)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=RESULTS, help="folder for vs_lammps_walls.md")
    args = ap.parse_args()
    ours, theirs = run_jaxdem(), run_lammps()
    lines = ["# A sphere inside a cylinder wall vs LAMMPS fix wall/gran zcylinder (`experiments/vs_lammps_walls.py`)",
             "", __doc__.split("\n\n")[1].strip(), ""] + table(
        ["t (tau)"] + [f"{c} {code}" for c in COLUMNS for code in ("jaxdem", "LAMMPS")],
        [[f"{i * EVERY * 1e-4:.1f}"] + [x for c in COLUMNS for x in (
            f"{ours[c][i]:.12f}", "-" if theirs is None else f"{theirs[c][i]:.12f}")]
         for i in range(STEPS // EVERY + 1)])
    if theirs is None:
        lines.append("\n`lmp` not found: LAMMPS columns not run.")
    else:
        diff = max(float(np.max(np.abs(ours[c] - theirs[c]))) for c in COLUMNS)
        lines.append(f"\nlargest difference over the run: {diff:.3g}")
    print(write_text(results_path("vs_lammps_walls.md", args.results), "\n".join(lines) + "\n"))


if __name__ == "__main__":
    main()
