"""A sphere inside a cylinder (a silo wall) and a cone (a hopper) side by side with LAMMPS.

One unit sphere (d = 1, m = 1) inside the vertical cylinder of radius 3 about the z axis,
k_n = 2e5, gamma_n = 50, k_t = (2/7) k_n, gamma_t = 0, mu = 0.5, dt = 1e-4, 5 tau:
- bounce (Hooke history law): no gravity, from (0.5, -0.5, 2) with v = (3, 1, 0) and spin
  w_z = 4: oblique impacts with sliding and sticking, several per tau;
- half-pipe, Hertz (LAMMPS's gran/hertz/history law): gravity g = 1 along +x, so the wall
  near x = 3 is a floor curved about the z axis; from rest on it at the Hooke weight
  overlap, v_y = 1, no spin: the grain slides, spins up, and rocks in the trough, in
  lasting contact where the wall's curvature enters the Hertz stiffness;
- half-pipe, rolling (Hooke, `pair granular` with `rolling sds 1e4 0 0.1`): the same
  start; the rolling torque and displacement scale with R_eff.
And the same three inside a cone (a hopper's funnel: radius 0.3 at z = 0, half-angle 30
deg, so that the grain cannot reach the orifice's rim): a bounce from (0.5, -0.5, 3) with
v = (3, 1, 0.2), spin w_z = 4, no gravity; and under g = 1 along -z, from rest on the
funnel at its contact point's height 3 (the Hooke weight overlap) with v_y = 1: it
circles down and around the funnel, Hertz and rolling as above.
LAMMPS: `fix wall/gran <law> zcylinder 3.0` (and `fix gravity`), and `fix wall/gran/region
<law> region` on a `region cone` with both end faces open; `fix nve/sphere`. jaxdem:
`CylinderWall((0, 0))` with radius 3 and `ConeWall((0, 0), z0=0, half_angle=30)` with rim
radius 0.3 (`walls`: R_eff = R_i R_w/(R_i + R_w), R_w = -2 r as LAMMPS), `integrator="lammps"`,
float64.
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
COLUMNS = ("x", "y", "v_x", "v_y", "w_z")
HISTORY = f"{K_N!r} NULL {GAMMA_N!r} 0.0 {MU!r} 1"  # gran/*/history coefficients (k_t = 2/7 k_n)
GRANULAR = (f"hooke {K_N:g} {GAMMA_N:g} tangential linear_history {2.0 / 7.0 * K_N!r} 0 {MU:g} "
            "rolling sds 1e4 0 0.1 damping mass_velocity")
# each law: LAMMPS pair style and coefficients, its wall/gran law, and jaxdem's scene and params for it
LAWS = {
    "Hooke": dict(pair_style=f"gran/hooke/history {HISTORY}", pair_coeff="", wall_law=f"hooke/history {HISTORY}",
                  scene=dict(), params=dict()),
    "Hertz": dict(pair_style=f"gran/hertz/history {HISTORY}", pair_coeff="", wall_law=f"hertz/history {HISTORY}",
                  scene=dict(normal="hertz_lammps"), params=dict()),
    "rolling": dict(pair_style="granular", pair_coeff=GRANULAR, wall_law=f"granular {GRANULAR}",
                    scene=dict(rolling="sds"), params=dict(k_roll=1e4, gamma_roll=0.0, mu_roll=0.1)),
}
CONE_R0, CONE_ANGLE, CONE_TOP = 0.3, 30.0, 20.0
_A = np.radians(CONE_ANGLE)
_M = np.array([-np.cos(_A), 0.0, np.sin(_A)])  # the funnel's inward normal at azimuth 0
_FUNNEL = np.array([CONE_R0 + 3.0 * np.tan(_A), 0.0, 3.0]) + (0.5 - 1.0 / K_N) * _M  # resting at height 3
# each start: the wall, the grain's start and the gravity
STARTS = {
    "bounce": dict(wall="cylinder", start=(0.5, -0.5, 2.0), velocity=(3.0, 1.0, 0.0), spin=(0.0, 0.0, 4.0),
                   gravity=(0.0, 0.0, 0.0)),
    "half-pipe": dict(wall="cylinder", start=(RADIUS - 0.5 + 1.0 / K_N, 0.0, 2.0), velocity=(0.0, 1.0, 0.0),
                      spin=(0.0, 0.0, 0.0), gravity=(1.0, 0.0, 0.0)),
    "cone bounce": dict(wall="cone", start=(0.5, -0.5, 3.0), velocity=(3.0, 1.0, 0.2), spin=(0.0, 0.0, 4.0),
                        gravity=(0.0, 0.0, 0.0)),
    "cone funnel": dict(wall="cone", start=tuple(float(c) for c in _FUNNEL), velocity=(0.0, 1.0, 0.0),
                        spin=(0.0, 0.0, 0.0), gravity=(0.0, 0.0, -1.0)),
}
CASES = {f"{start}, {law}": {**STARTS[start], **LAWS[law]} for start, law in (
    ("bounce", "Hooke"), ("half-pipe", "Hertz"), ("half-pipe", "rolling"),
    ("cone bounce", "Hooke"), ("cone funnel", "Hertz"), ("cone funnel", "rolling"))}


def lammps_input(case):
    x, v, w, g = case["start"], case["velocity"], case["spin"], case["gravity"]
    gravity = f"fix 3 all gravity {float(np.linalg.norm(g))!r} vector {g[0]!r} {g[1]!r} {g[2]!r}\n" if any(g) else ""
    if case["wall"] == "cylinder":
        box, wall = "-4 4 -4 4 0 4", f"fix 2 all wall/gran {case['wall_law']} zcylinder {RADIUS!r}"
    else:
        top = CONE_R0 + CONE_TOP * np.tan(_A)
        box = f"-8 8 -8 8 -1 {CONE_TOP + 1:g}"
        wall = (f"region funnel cone z 0 0 {CONE_R0!r} {float(top)!r} 0 {CONE_TOP!r} open 1 open 2 units box\n"
                f"fix 2 all wall/gran/region {case['wall_law']} region funnel")
    return f"""units lj
atom_style sphere
atom_modify map array
boundary f f f
region box block {box}
create_box 1 box
create_atoms 1 single {x[0]!r} {x[1]!r} {x[2]!r}
set atom 1 diameter 1.0 density {6.0 / np.pi!r}
velocity all set {v[0]!r} {v[1]!r} {v[2]!r}
set atom 1 omega {w[0]!r} {w[1]!r} {w[2]!r}
pair_style {case['pair_style']}
pair_coeff * * {case['pair_coeff']}
comm_modify vel yes
fix 1 all nve/sphere
{wall}
{gravity}compute om all property/atom omegaz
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


def run_lammps(case):
    out = run_lammps_thermo(lammps_input(case), "in.wall")
    if out is None:
        return None
    rows = [line.split() for line in out.splitlines() if re.match(r"^\s+\d+(\s+\S+){5}\s*$", line)]
    table = np.array([[float(v) for v in r] for r in rows])
    return {c: table[:, k + 1] for k, c in enumerate(COLUMNS)}


def run_jaxdem(case):
    if case["wall"] == "cylinder":
        box, wall, offset = (8.0, 8.0, 4.0), jd.CylinderWall((0.0, 0.0)), RADIUS
    else:
        box, wall, offset = (16.0, 16.0, CONE_TOP), jd.ConeWall((0.0, 0.0), z0=0.0, half_angle=CONE_ANGLE), CONE_R0
    scene = jd.Scene(box=box, boundary="free", walls=(wall,), neighbor_method="all_pairs", integrator="lammps",
                     tangential_damping=False, **case["scene"])
    params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, mu=MU, gravity=case["gravity"], wall_offset=[offset],
                            **case["params"])
    state = jd.init_state(scene, params, np.array([case["start"]]), 0.5, velocity=[case["velocity"]],
                          angular_velocity=[case["spin"]])
    observe = lambda s: (s.position[0, 0], s.position[0, 1], s.velocity[0, 0], s.velocity[0, 1],
                         s.angular_velocity[0, 2])
    _, obs = jd.rollout(scene, params, state, STEPS, observe=observe, observe_every=EVERY)
    x, v, w = case["start"], case["velocity"], case["spin"]
    first = dict(zip(COLUMNS, (x[0], x[1], v[0], v[1], w[2])))
    return {c: np.concatenate([[first[c]], np.asarray(v)]) for c, v in zip(COLUMNS, obs)}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=RESULTS, help="folder for vs_lammps_walls.md")
    args = ap.parse_args()
    lines = ["# A sphere inside a cylinder and a cone vs LAMMPS fix wall/gran (`experiments/vs_lammps_walls.py`)",
             "", __doc__.split("\n\n")[1].strip(), ""]
    for name, case in CASES.items():
        ours, theirs = run_jaxdem(case), run_lammps(case)
        lines += [f"## {name}", ""] + table(
            ["t (tau)"] + [f"{c} {code}" for c in COLUMNS for code in ("jaxdem", "LAMMPS")],
            [[f"{i * EVERY * 1e-4:.1f}"] + [x for c in COLUMNS for x in (
                f"{ours[c][i]:.12f}", "-" if theirs is None else f"{theirs[c][i]:.12f}")]
             for i in range(STEPS // EVERY + 1)])
        if theirs is None:
            lines.append("\n`lmp` not found: LAMMPS columns not run.")
        else:
            diff = max(float(np.max(np.abs(ours[c] - theirs[c]))) for c in COLUMNS)
            lines.append(f"\nlargest difference over the run: {diff:.3g}")
            print(f"{name}: largest difference {diff:.3g}", flush=True)
        lines.append("")
    print(write_text(results_path("vs_lammps_walls.md", args.results), "\n".join(lines)))


if __name__ == "__main__":
    main()
