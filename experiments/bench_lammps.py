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

import os
import re
import subprocess
import time

import numpy as np


def write_data(path, pos, box, velocity=None, omega=None):
    """The configuration as a LAMMPS data file (`jaxdem.io.write_lammps_data`: atom_style
    sphere, diameter 1, density 6/pi so m = 1, type 1 = mobile); box = (Lx, Ly, Lz) with
    the origin at 0, x and y periodic, a floor at z = 0. Written from a float64 State."""
    import jax
    import jax.numpy as jnp

    import jaxdem
    from jaxdem.io import write_lammps_data
    scene = jaxdem.Scene(box=tuple(box), boundary="periodic_xy", walls=(jaxdem.PlaneWall((0.0, 0.0, 1.0)),))
    with jax.enable_x64(True):
        state = jaxdem.init_state(scene, jaxdem.make_params(scene, dtype=jnp.float64), pos, 0.5, velocity=velocity,
                                  angular_velocity=omega, dtype=jnp.float64)
        write_lammps_data(path, state, scene)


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
    from jaxdem.io import read_lammps_data
    os.makedirs(workdir, exist_ok=True)
    data_in = os.path.join(workdir, "settle_in.lmp")
    out = os.path.join(workdir, "settle_out.lmp")
    write_data(data_in, pos, box)
    script = os.path.join(workdir, "in.settle")
    with open(script, "w") as f:
        f.write(input_script(data_in, steps, "history", thermo=max(1, steps // 10),
                             tail=f"write_data {out} nocoeff\n"))
    r = run(lmp, script, workdir)
    if "error" in r:
        raise RuntimeError(f"LAMMPS settling failed:\n{r['error']}")
    settled = read_lammps_data(out)
    p, v, w = settled["position"], settled["velocity"], settled["angular_velocity"]
    for a in range(2):
        p[:, a] = np.mod(p[:, a], box[a])
    kes = [float(x) for x in re.findall(r"^\s*\d+\s+([0-9.eE+-]+)\s*$", r["output"], re.M)]
    info = dict(settle_steps=steps, settle_loop_s=r["loop_s"], settle_ke_per_grain=kes[-1] if kes else None,
                settle_ke_history=kes)
    return p, v, w, info
