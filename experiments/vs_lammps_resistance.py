"""Rolling and twisting resistance side by side with LAMMPS `pair granular`.

Two cases of a unit sphere (d = 1, m = 1) on the wall z = 0 under g = 1, Hooke normal
k_n = 2e5, gamma_n = 50 (mass_velocity damping), linear_history tangential
k_t = (2/7) k_n, mu = 0.5, dt = 1e-4, 5 tau:
- rolling: v_x = 1, w_y = 2 (rolling without slip), `rolling sds 1e4 0 0.1`:
  v_x falls at (5/7) mu_roll g = 0.0714 per tau;
- twisting: at rest spinning at w_z = 2, `twisting sds 10 1 0.05`: w_z falls at
  mu_twist m g / I = 0.5 per tau, then the damped spring holds it.
LAMMPS: `pair_style granular` with the same coefficients, `fix wall/gran granular`,
`fix nve/sphere`; jaxdem: `Scene(rolling="sds" | twisting="sds", integrator="lammps")`,
float64. Prints both series and writes experiments/results/vs_lammps_resistance.md;
without `lmp` on PATH it prints jaxdem's series only and says so.

Run: python experiments/vs_lammps_resistance.py [--results DIR]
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
K_N, GAMMA_N, MU = 2e5, 50.0, 0.5
CASES = {
    "rolling": dict(keyword="rolling sds 1e4 0 0.1", scene=dict(rolling="sds"),
                    params=dict(k_roll=1e4, gamma_roll=0.0, mu_roll=0.1), velocity=(1.0, 0.0, 0.0),
                    spin=(0.0, 2.0, 0.0), columns=("v_x", "w_y")),
    "twisting": dict(keyword="twisting sds 10 1 0.05", scene=dict(twisting="sds"),
                     params=dict(k_twist=10.0, gamma_twist=1.0, mu_twist=0.05), velocity=(0.0, 0.0, 0.0),
                     spin=(0.0, 0.0, 2.0), columns=("w_z",)),
}
Z0 = 0.5 - 1.0 / K_N  # resting overlap m g / k_n


def lammps_input(case):
    law = (f"hooke {K_N:g} {GAMMA_N:g} tangential linear_history {2.0 / 7.0 * K_N!r} 0 {MU:g} "
           f"{case['keyword']} damping mass_velocity")
    vx, _, _ = case["velocity"]
    wx, wy, wz = case["spin"]
    return f"""units lj
atom_style sphere
atom_modify map array
boundary p p f
region box block -5 5 -5 5 -1 5
create_box 1 box
create_atoms 1 single 0 0 {Z0!r}
set atom 1 diameter 1.0 density {6.0 / np.pi!r}
velocity all set {vx!r} 0 0
set atom 1 omega {wx!r} {wy!r} {wz!r}
pair_style granular
pair_coeff * * {law}
comm_modify vel yes
fix 1 all nve/sphere
fix 2 all wall/gran granular {law} zplane 0.0 NULL
fix 3 all gravity 1.0 vector 0 0 -1
compute om all property/atom omegay omegaz
variable v_x equal vx[1]
variable w_y equal c_om[1][1]
variable w_z equal c_om[1][2]
timestep 1e-4
thermo_style custom step v_v_x v_w_y v_w_z
thermo_modify format float %.15g
thermo {EVERY}
run {STEPS}
"""


def run_lammps(case):
    out = run_lammps_thermo(lammps_input(case), "in.resistance")
    if out is None:
        return None
    rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+\s+\S+\s+\S+\s+\S+\s*$", line)]
    thermo = np.array([[float(v) for v in r] for r in rows])
    return {"v_x": thermo[:, 1], "w_y": thermo[:, 2], "w_z": thermo[:, 3]}


def run_jaxdem(case):
    scene = jd.Scene(box=(50.0, 50.0, 50.0), boundary="free", walls=(jd.PlaneWall(),), neighbor_method="all_pairs",
                     integrator="lammps", tangential_damping=False, **case["scene"])
    params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, mu=MU, gravity=(0.0, 0.0, -1.0), **case["params"])
    state = jd.init_state(scene, params, np.array([[0.0, 0.0, Z0]]), 0.5, velocity=[case["velocity"]],
                          angular_velocity=[case["spin"]])
    _, obs = jd.rollout(scene, params, state, STEPS, observe=lambda s: (s.velocity[0, 0], s.angular_velocity[0, 1],
                                                                        s.angular_velocity[0, 2]), observe_every=EVERY)
    first = {"v_x": case["velocity"][0], "w_y": case["spin"][1], "w_z": case["spin"][2]}
    return {k: np.concatenate([[first[k]], np.asarray(v)]) for k, v in zip(("v_x", "w_y", "w_z"), obs, strict=True)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=RESULTS, help="folder for vs_lammps_resistance.md")
    args = ap.parse_args()
    lines = ["# Rolling and twisting resistance vs LAMMPS pair granular (`experiments/vs_lammps_resistance.py`)", "",
             __doc__.split("\n\n")[1].strip(), ""]
    for name, case in CASES.items():
        ours, theirs = run_jaxdem(case), run_lammps(case)
        lines += [f"## {name}", ""] + table(
            ["t (tau)"] + [f"{c} {code}" for c in case["columns"] for code in ("jaxdem", "LAMMPS")],
            [[f"{i * EVERY * 1e-4:.1f}"] + [x for c in case["columns"] for x in (
                f"{ours[c][i]:.12f}", "-" if theirs is None else f"{theirs[c][i]:.12f}")]
             for i in range(STEPS // EVERY + 1)])
        if theirs is None:
            lines.append("\n`lmp` not found: LAMMPS columns not run.")
        else:
            diff = max(float(np.max(np.abs(ours[c] - theirs[c]))) for c in case["columns"])
            lines.append(f"\nlargest difference over the run: {diff:.3g}")
        lines.append("")
    print(write_text(results_path("vs_lammps_resistance.md", args.results), "\n".join(lines)))


if __name__ == "__main__":
    main()
