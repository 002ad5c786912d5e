"""LAMMPS side of the step benchmark: data files, input scripts, runs, settling.

Mapping of the jaxdem reference grain onto LAMMPS (units lj, d = 1, m = 1):
  atom_style sphere, diameter 1, density 6/pi (so m = 1, I = 0.4 m R^2 as in jaxdem);
  pair_style gran/hooke/history Kn Kt gamma_n gamma_t xmu dampflag
             = 2e5 NULL(=2/7 Kn) 50 0 0.5 1   (gamma_n multiplies m_eff, as in jaxdem);
  fix wall/gran hooke/history with the same numbers, zplane 0 NULL (floor at z = 0);
  fix nve/sphere, fix gravity 1 vector 0 0 -1, timestep 1e-4, skin 0.1 bin, delay 0.
Frictionless: LAMMPS has no history-free frictionless granular style, so gran/hooke
(no shear history) with xmu = 0 is used; it still evaluates the tangential terms.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import time

import numpy as np

DENSITY = 6.0 / math.pi


def write_data(path, pos, box, velocity=None, omega=None):
    """atom_style sphere data file; box = (Lx, Ly, Lz) with the origin at 0."""
    n = pos.shape[0]
    lx, ly, lz = box
    with open(path, "w") as f:
        f.write("jaxdem benchmark configuration\n\n")
        f.write(f"{n} atoms\n1 atom types\n\n")
        f.write(f"0.0 {lx:.17g} xlo xhi\n0.0 {ly:.17g} ylo yhi\n0.0 {lz:.17g} zlo zhi\n\n")
        f.write("Atoms # sphere\n\n")
        f.writelines(f"{i} 1 1.0 {DENSITY:.17g} {x:.17g} {y:.17g} {z:.17g}\n"
                     for i, (x, y, z) in enumerate(pos, start=1))
        if velocity is not None:
            w = np.zeros_like(velocity) if omega is None else omega
            f.write("\nVelocities\n\n")
            f.writelines(f"{i} {v[0]:.17g} {v[1]:.17g} {v[2]:.17g} {o[0]:.17g} {o[1]:.17g} {o[2]:.17g}\n"
                         for i, (v, o) in enumerate(zip(velocity, w), start=1))


def read_data(path):
    """Positions, velocities, angular velocities (sorted by atom id) of a write_data file."""
    with open(path) as f:
        lines = f.read().splitlines()
    sec, atoms, vels = None, {}, {}
    for line in lines:
        s = line.split("#")[0].strip()
        if not s:
            continue
        if s in ("Atoms", "Velocities") or s.startswith("Atoms") or s.startswith("Velocities"):
            sec = s.split()[0]
            continue
        if s[0].isalpha():
            sec = None if not s.endswith("xhi") else sec
            continue
        p = s.split()
        if sec == "Atoms" and len(p) >= 7:
            atoms[int(p[0])] = [float(p[4]), float(p[5]), float(p[6])]
        elif sec == "Velocities" and len(p) >= 7:
            vels[int(p[0])] = [float(x) for x in p[1:7]]
    ids = sorted(atoms)
    pos = np.array([atoms[i] for i in ids])
    vw = np.array([vels.get(i, [0.0] * 6) for i in ids])
    return pos, vw[:, :3], vw[:, 3:]


def input_script(data, steps, model, thermo=None, tail=""):
    if model == "history":
        pair = "gran/hooke/history 2e5 NULL 50.0 0.0 0.5 1"
        wall = "hooke/history 2e5 NULL 50.0 0.0 0.5 1"
    elif model == "frictionless":
        pair = "gran/hooke 2e5 NULL 50.0 0.0 0.0 0"
        wall = "hooke 2e5 NULL 50.0 0.0 0.0 0"
    else:
        raise ValueError(model)
    return f"""units lj
atom_style sphere
boundary p p fm
processors * * 1
comm_modify vel yes
read_data {data}
pair_style {pair}
pair_coeff * *
neighbor 0.1 bin
neigh_modify delay 0 every 1 check yes
fix integ all nve/sphere
fix grav all gravity 1.0 vector 0 0 -1
fix floor all wall/gran {wall} zplane 0.0 NULL
timestep 1e-4
compute ke all ke
thermo_style custom step c_ke
thermo {thermo or steps}
run {steps}
{tail}"""


def run(lmp, script_path, workdir):
    """Runs `lmp -in script` on 1 rank, 1 thread; parses the Loop time line."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    t0 = time.perf_counter()
    c0 = os.times()
    p = subprocess.run([lmp, "-in", script_path, "-log", "none", "-nocite"], capture_output=True, text=True,
                       env=env, cwd=workdir)
    c1 = os.times()
    wall = time.perf_counter() - t0
    out = p.stdout + p.stderr
    m = re.findall(r"Loop time of ([0-9.eE+-]+) on (\d+) procs for (\d+) steps with (\d+) atoms", out)
    if p.returncode != 0 or not m:
        return dict(error=out[-2000:], returncode=p.returncode)
    loop, procs, nsteps, natoms = float(m[-1][0]), int(m[-1][1]), int(m[-1][2]), int(m[-1][3])
    builds = re.findall(r"Neighbor list builds = (\d+)", out)
    dang = re.findall(r"Dangerous builds = (\d+)", out)
    neighs = re.findall(r"Ave neighs/atom = ([0-9.eE+-]+)", out)
    ke = re.findall(r"^\s*\d+\s+([0-9.eE+-]+)\s*$", out, re.M)
    return dict(loop_s=loop, procs=procs, steps=nsteps, atoms=natoms, wall_s=wall,
                cpu_s=(c1.children_user + c1.children_system) - (c0.children_user + c0.children_system),
                atom_steps_per_s=natoms * nsteps / loop,
                builds=int(builds[-1]) if builds else None, dangerous=int(dang[-1]) if dang else None,
                ave_neighs=float(neighs[-1]) if neighs else None, ke_last=float(ke[-1]) if ke else None,
                output=out)


def settle(lmp, pos, box, steps, workdir):
    """Lets the pack settle under gravity with the frictional reference grain.
    Returns (positions, velocities, angular velocities, info)."""
    os.makedirs(workdir, exist_ok=True)
    data = os.path.join(workdir, "settle_in.lmp")
    out = os.path.join(workdir, "settle_out.lmp")
    write_data(data, pos, box)
    script = os.path.join(workdir, "in.settle")
    with open(script, "w") as f:
        f.write(input_script(data, steps, "history", thermo=max(1, steps // 10),
                             tail=f"write_data {out} nocoeff\n"))
    r = run(lmp, script, workdir)
    if "error" in r:
        raise RuntimeError(f"LAMMPS settling failed:\n{r['error']}")
    p, v, w = read_data(out)
    for a in range(2):
        p[:, a] = np.mod(p[:, a], box[a])
    kes = [float(x) for x in re.findall(r"^\s*\d+\s+([0-9.eE+-]+)\s*$", r["output"], re.M)]
    info = dict(settle_steps=steps, settle_loop_s=r["loop_s"], settle_ke_per_grain=kes[-1] if kes else None,
                settle_ke_history=kes)
    return p, v, w, info
