"""The same chute in jaxdem and in LAMMPS, side by side.

jaxdem builds and settles a pile over a rough frozen base, writes it as a LAMMPS data
file, and both codes run it tilted to theta from that configuration: LAMMPS with
`pair_style gran/hooke/history` (k_t = 2/7 k_n, gamma_t = 0, mu = 0.5), `fix
nve/sphere` on the flowing grains and `fix freeze` on the base (so a base contact uses
m_eff = m of the flowing grain, as jaxdem does); jaxdem with `integrator="lammps"`
(the same velocity Verlet). Profiles of both are binned by the same code
(`jaxdem.measure` definitions: centre binning, mass-weighted v_x). Prints and writes
experiments/results/vs_lammps.{md,json}: steady mean velocity, profiles, and
particle-steps per second of each. Skips (exit 0) where `lmp` is not installed.

Two more runs start from a pile LAMMPS makes (`lammps_pile_input`), read by jaxdem as a
LAMMPS user's file (`chute.from_lammps_data`, frozen type 2):
- `--same-pile R`: R realisations of one pile (tiny LAMMPS `velocity create` velocities),
  each run by LAMMPS and by jaxdem (float32, compensated float32 and float64 ensembles): <v_x> per tau and the
  profiles as realisation means with each code's spread (vs_lammps_same_pile.{md,json}).
- `--long`: one 20 x 10 d, h = 20 pile run to steady flow by both codes side by side, one
  core each, resumable (LAMMPS in restart segments, jaxdem as a `jaxdem chute` run file
  resumed with `--resume`): steady <v_x>, drift and phi (vs_lammps_long.{md,json}).

    python experiments/vs_lammps.py [--theta 24 --height 10 --lx 10 --ly 5 --steps 200000]
    python experiments/vs_lammps.py --same-pile 8
    python experiments/vs_lammps.py --long
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import (CACHE, LAMMPS_SPHERE_HEADER, RESULTS, lammps_chute_fixes, lammps_hooke_pile,  # noqa: E402
                     results_path, table, write_json, write_text)


def lammps_input(theta, steps, dump_every, k_n, gamma_n, mu, dt):
    return lammps_hooke_pile("chute.data", k_n, gamma_n, mu, processors=True) + lammps_chute_fixes(theta) + f"""\
timestep {dt!r}
compute vx flow reduce ave vx
thermo_style custom step c_vx
thermo {dump_every}
dump d flow custom {dump_every} traj.dump id x y z vx vy vz radius
dump_modify d sort id
run {steps}
"""


def short_trajectory(lmp, steps=2000, every=500):
    """Same start, same steps: max |v_jaxdem - v_LAMMPS| over the flowing grains at each
    dump (float64 jaxdem, history and velocities zeroed at the start since a data file
    carries no contact history). Before chaos amplifies round-off, the two codes must
    agree to round-off if their physics is the same."""
    import jax
    import jax.numpy as jnp
    import jaxdem
    from jaxdem import io
    from jaxdem.scenes import chute as CH
    jax.config.update("jax_enable_x64", True)
    c = CH.build(CH.ChuteConfig(lx=5.25, ly=5.25, height=4, theta=24), settle_steps=20_000, integrator="lammps")
    st = c.state.replace(history=jnp.zeros_like(c.state.history), velocity=jnp.zeros_like(c.state.velocity),
                         angular_velocity=jnp.zeros_like(c.state.angular_velocity))
    st = jaxdem.initial_forces(c.scene, c.params, st)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        io.write_lammps_data(os.path.join(tmp, "chute.data"), st, c.scene)
        text = lammps_input(24.0, steps, every, 2e5, 50.0, 0.5, 1e-4).replace(
            "dump_modify d sort id", "dump_modify d sort id format float %.17g")
        with open(os.path.join(tmp, "in.chute"), "w") as f:
            f.write(text)
        subprocess.run([lmp, "-in", "in.chute", "-screen", "none"], cwd=tmp, check=True)
        frames = io.read_lammps_dump(os.path.join(tmp, "traj.dump"))
    n_base, done, s = int(np.asarray(st.frozen).sum()), 0, st
    for fr in frames:
        if fr["step"] > done:
            s, _, _ = jaxdem.run(c.scene, c.params, s, fr["step"] - done, chunk=fr["step"] - done)
            done = fr["step"]
        v = np.asarray(s.velocity)[fr["id"] - 1]
        v_lammps = np.stack([fr["vx"], fr["vy"], fr["vz"]], axis=1)
        rows.append((fr["step"], float(np.abs(v - v_lammps).max()), float(v[:, 0].mean()), float(fr["vx"].mean())))
    jax.config.update("jax_enable_x64", False)
    return n_base, len(frames[0]["id"]), rows


def binned(z, vx, radius, z0, dz, n_bins, area):
    """phi(z) and mass-weighted v_x(z) (mass = d^3), centre binning as jaxdem.analysis."""
    b = np.floor((z - z0) / dz).astype(int)
    ok = (b >= 0) & (b < n_bins)
    vol = 4.0 / 3.0 * np.pi * radius ** 3
    m = (2 * radius) ** 3
    phi = np.bincount(b[ok], vol[ok], n_bins) / (area * dz)
    msum = np.bincount(b[ok], m[ok], n_bins)
    v = np.bincount(b[ok], (m * vx)[ok], n_bins) / np.where(msum > 0, msum, 1)
    return phi, v, msum


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--long", action="store_true",
                    help="the long run to steady flow on a LAMMPS-made pile (defaults 20 x 10 d, h 20, "
                         "2,500,000 steps of 2e-4 tau; resumable), to vs_lammps_long.{md,json}")
    ap.add_argument("--same-pile", type=int, metavar="R",
                    help="R >= 2 realisations of one LAMMPS-made pile run by both codes (default box 10 x 5 d, "
                         "h 10, 200,000 steps of 1e-4 tau), to vs_lammps_same_pile.{md,json}")
    ap.add_argument("--theta", type=float, default=24.0)
    ap.add_argument("--height", type=float, help="pile height (d; default 10, --long 20)")
    ap.add_argument("--lx", type=float, help="box length (d; default 10, --long 20)")
    ap.add_argument("--ly", type=float, help="box width (d; default 5, --long 10)")
    ap.add_argument("--steps", type=int, help="steps (default 200,000, --long 2,500,000)")
    ap.add_argument("--dt", type=float, help="--long: time step (tau, default 2e-4)")
    ap.add_argument("--seg-steps", type=int, default=100_000, help="--long: steps per LAMMPS segment")
    ap.add_argument("--cache", help="--long: folder of the pile, restart and run files "
                                    "(default experiments/results/cache/vs_lammps_long)")
    ap.add_argument("--sample-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", metavar="JSON", help="only rewrite the .md from a saved results .json")
    ap.add_argument("--results", default=RESULTS, help="folder for the results")
    args = ap.parse_args()
    for name, short, long_ in (("height", 10.0, 20.0), ("lx", 10.0, 20.0), ("ly", 5.0, 10.0),
                               ("steps", 200_000, 2_500_000)):
        if getattr(args, name) is None:
            setattr(args, name, long_ if args.long else short)
    if args.long and (args.steps % args.seg_steps or args.seg_steps % args.sample_every):
        ap.error(f"--steps ({args.steps}) must be a multiple of --seg-steps ({args.seg_steps}), "
                 f"itself a multiple of --sample-every ({args.sample_every})")
    if args.same_pile and (args.steps % args.sample_every or args.sample_every % 50):
        ap.error(f"--steps ({args.steps}) must be a multiple of --sample-every ({args.sample_every}), itself a "
                 "multiple of 50 (jaxdem's profile samples)")
    if args.same_pile is not None and args.same_pile < 2:
        ap.error(f"--same-pile must be >= 2 realisations (a spread needs two), got {args.same_pile}")
    if args.same_pile and args.long:
        ap.error("--same-pile and --long are separate runs: give one")
    for name in ("lx", "ly"):
        cells = getattr(args, name) / LATTICE_SPACING
        if (args.long or args.same_pile) and (abs(cells - round(cells)) > 1e-9 or cells < 3):
            ap.error(f"--{name} ({getattr(args, name)}) must be a multiple of {LATTICE_SPACING} d, at least "
                     f"{3 * LATTICE_SPACING}, for a LAMMPS-made pile (its lattice is periodic in x and y; a chute "
                     "box side is >= 3.5 d)")
    if args.report:
        with open(args.report) as f:
            out = json.load(f)
        kind = "same_pile" if "realisations" in out else "long" if "drift" in out.get("lammps", {}) else "short"
        print(dict(same_pile=report_same_pile, long=report_long, short=report)[kind](out, args.results))
        return
    lmp = shutil.which("lmp") or shutil.which("lmp_serial")
    if lmp is None:
        print("vs_lammps: `lmp` not found (apt-get install -y lammps); skipped")
        return
    if args.same_pile:
        out = same_pile(lmp, args)
        write_json(results_path("vs_lammps_same_pile.json", args.results), out)
        print(report_same_pile(out, args.results))
        return
    if args.long:
        out = long_run(lmp, args)
        write_json(results_path("vs_lammps_long.json", args.results), out)
        print(report_long(out, args.results))
        return
    n_base_short, n_short, traj = short_trajectory(lmp)
    from jaxdem import analysis as M
    from jaxdem import io
    from jaxdem.app import chute_run as CR
    from jaxdem.scenes import chute as CH
    k_n, gamma_n, mu, dt = 2e5, 50.0, 0.5, 1e-4
    cfg = CH.ChuteConfig(theta=args.theta, height=args.height, lx=args.lx, ly=args.ly, seed=args.seed)
    chute = CH.build(cfg, k_n=k_n, gamma_n=gamma_n, mu=mu, dt=dt, integrator="lammps")
    area, dz = cfg.lx * cfg.ly, 1.0
    n_bins = int(np.ceil((chute.scene.box[2] + 2.0) / dz))
    n_flow = int(np.sum(~np.asarray(chute.state.frozen)))

    t0 = time.perf_counter()
    res = CR.run_chute(chute, args.steps, sample_every=args.sample_every, dz=dz)
    jax_wall = time.perf_counter() - t0

    with tempfile.TemporaryDirectory() as tmp:
        io.write_lammps_data(os.path.join(tmp, "chute.data"), chute.state, chute.scene)
        with open(os.path.join(tmp, "in.chute"), "w") as f:
            f.write(lammps_input(args.theta, args.steps, args.sample_every, k_n, gamma_n, mu, dt))
        t0 = time.perf_counter()
        proc = subprocess.run([lmp, "-in", "in.chute", "-log", "log.lammps", "-screen", "none"], cwd=tmp,
                              capture_output=True, text=True)
        lmp_wall = time.perf_counter() - t0
        log_path = os.path.join(tmp, "log.lammps")
        log = open(log_path).read() if os.path.exists(log_path) else ""
        if proc.returncode != 0:
            raise RuntimeError(f"LAMMPS failed:\n{log[-2000:]}\n{proc.stderr[-2000:]}")
        frames = io.read_lammps_dump(os.path.join(tmp, "traj.dump"))
        loop = [line for line in log.splitlines() if line.startswith("Loop time")]
    lmp_series = np.asarray([fr["vx"].mean() for fr in frames[1:]])
    half = len(frames) // 2
    acc = [binned(fr["z"], fr["vx"], fr["radius"], chute.z_base, dz, n_bins, area) for fr in frames[half + 1:]]
    msum = np.sum([a[2] for a in acc], axis=0)
    lmp_phi = np.mean([a[0] for a in acc], axis=0)
    lmp_vx = np.sum([a[1] * a[2] for a in acc], axis=0) / np.where(msum > 0, msum, 1)
    prof = res["profiles"]
    window = res["window"]
    lmp_mean = float(np.mean(lmp_series[-window:]))
    top, surface = M.pile_extent(dict(z=prof["z"], phi=lmp_phi))
    bulk = M.bulk_slice(prof, 0.0, surface)
    out = dict(short_trajectory=traj, short_base=n_base_short, short_grains=n_short, window=window,
               sample_every=args.sample_every, theta=args.theta, height=args.height, lx=args.lx, ly=args.ly,
               steps=args.steps, n_grains=n_flow,
               jaxdem=dict(mean_vx=res["mean_vx"], regime=res["regime"], phi_bulk=res["phi_bulk"],
                           particle_steps_per_s=n_flow * args.steps / jax_wall, wall_s=jax_wall,
                           series=res["series"]["mean_vx"].tolist(), vx=prof["vx"].tolist(), phi=prof["phi"].tolist()),
               lammps=dict(mean_vx=lmp_mean, regime=M.flow_regime(lmp_series, window),
                           phi_bulk=float(np.mean(lmp_phi[bulk])), particle_steps_per_s=n_flow * args.steps / lmp_wall,
                           wall_s=lmp_wall, loop=loop, series=lmp_series.tolist(), vx=lmp_vx.tolist(),
                           phi=lmp_phi.tolist()),
               z=prof["z"].tolist(), machine=f"{platform.machine()}, {os.cpu_count()} cores; {proc.args[0]}")
    write_json(results_path("vs_lammps.json", args.results), out)
    print(report(out, args.results))


def report(out, results):
    """Writes vs_lammps.md under `results` from a run's results (also from a saved
    .json with --report) and returns its text. The steady mean velocity is the mean of
    the <v_x> series over the second half of the run (the span the profiles average)."""
    from jaxdem import analysis as M
    j, lm = out["jaxdem"], out["lammps"]
    half = {}
    for name, r in (("jaxdem", j), ("lammps", lm)):
        ser = np.asarray(r["series"], float)
        half[name] = float(np.mean(ser[len(ser) // 2:]))
        r["window_means"] = M.window_means(ser, out["window"]).tolist()
    rel_half = abs(half["jaxdem"] - half["lammps"]) / abs(half["lammps"])
    rel_last = abs(j["mean_vx"] - lm["mean_vx"]) / abs(lm["mean_vx"])
    steps, every = out["steps"], out["sample_every"]
    window = out["window"]
    lines = [f"# jaxdem vs LAMMPS: chute theta = {out['theta']:g}, h = {out['height']:g}, "
             f"{out['lx']:g} x {out['ly']:g} d, {out['n_grains']} flowing grains, {steps} steps", "",
             f"Machine: {out['machine']}. `python experiments/vs_lammps.py --steps {steps}`. Steady mean: <v_x> "
             f"averaged over the second half of the run ({steps // 2} steps); last window: the last {window} samples "
             f"(of {every} steps); profiles over the second half.", ""]
    lines += table(["", "jaxdem (integrator=lammps)", "LAMMPS", "difference"], [
        ["steady <v_x>, second half (d/tau)", f"{half['jaxdem']:.4f}", f"{half['lammps']:.4f}",
         f"{100 * rel_half:.1f}%"],
        ["<v_x>, last window (d/tau)", f"{j['mean_vx']:.4f}", f"{lm['mean_vx']:.4f}", f"{100 * rel_last:.1f}%"],
        ["<v_x> window means", ", ".join(f"{v:.3f}" for v in j["window_means"]),
         ", ".join(f"{v:.3f}" for v in lm["window_means"]), ""],
        ["regime (5% criterion)", j["regime"], lm["regime"], ""],
        ["phi bulk", f"{j['phi_bulk']:.4f}", f"{lm['phi_bulk']:.4f}", f"{abs(j['phi_bulk'] - lm['phi_bulk']):.4f}"],
        ["particle-steps/s", f"{j['particle_steps_per_s']:.3g}", f"{lm['particle_steps_per_s']:.3g}", ""],
        ["wall time (s)", f"{j['wall_s']:.1f}", f"{lm['wall_s']:.1f}", ""]])
    z = out["z"]
    top = max(k for k in range(len(z)) if lm["phi"][k] > 0.5 * max(lm["phi"]))
    lines += [""] + table(["z (d)", "v_x jaxdem", "v_x LAMMPS", "phi jaxdem", "phi LAMMPS"], [
        [f"{z[k]:.1f}", f"{j['vx'][k]:.4f}", f"{lm['vx'][k]:.4f}", f"{j['phi'][k]:.3f}", f"{lm['phi'][k]:.3f}"]
        for k in range(top + 1)])
    lines += ["", f"Short-time check (same start, {out['short_grains']} flowing grains on {out['short_base']} base "
              "grains, h = 4, 5.25 x 5.25 d, theta = 24, jaxdem float64, LAMMPS dump at %.17g):", ""]
    lines += table(["step", "max abs v difference (d/tau)", "<v_x> jaxdem", "<v_x> LAMMPS"],
                   [[st, f"{dv:.2e}", f"{a:.8f}", f"{b:.8f}"] for st, dv, a, b in out["short_trajectory"]])
    return write_text(results_path("vs_lammps.md", results), "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- a LAMMPS-made pile

LATTICE_SPACING = 1.25  # d, the simple-cubic lattice LAMMPS fills the box with before the pile falls
BASE_TOP = 1.2          # d, grains with centres below this after settling on the flat wall become the base


def lammps_pile_input(lx, ly, height, seed, k_n, gamma_n, mu, dt, fall_tau=30.0, rest_tau=10.0):
    """A LAMMPS input that makes a chute pile the LAMMPS way and writes it to pile.data:
    unit grains (density 6/pi, so m = d^3) on a simple-cubic lattice of spacing 1.25 d,
    jittered by up to 0.1 d (LAMMPS seed 4321 + seed), fall for `fall_tau` onto a flat frictional wall at z = 0
    (`fix wall/gran`, the pair's material); the grains with centres below 1.2 d become
    type 2, the frozen rough base (`fix freeze`), the wall is removed, and the rest settle
    for `rest_tau` more; velocities and spins are then zeroed (a data file carries no
    contact history). Enough lattice layers for `height` d of grains at PHI_NOMINAL over
    a base of about one grain per d^2. lx, ly: multiples of 1.25 d (a periodic lattice)."""
    from jaxdem.scenes.chute import PHI_NOMINAL
    nx, ny = round(lx / LATTICE_SPACING), round(ly / LATTICE_SPACING)
    if abs(nx * LATTICE_SPACING - lx) > 1e-9 or abs(ny * LATTICE_SPACING - ly) > 1e-9:
        raise ValueError(f"lx, ly ({lx}, {ly}) must be multiples of {LATTICE_SPACING} d")
    n = height * lx * ly * PHI_NOMINAL / (np.pi / 6.0) + lx * ly
    layers = int(np.ceil(n / (nx * ny)))
    z_fill = 1.0 + layers * LATTICE_SPACING
    wall = f"hooke/history {k_n!r} NULL {gamma_n!r} 0.0 {mu!r} 1"
    return LAMMPS_SPHERE_HEADER + f"""region box block 0 {lx!r} 0 {ly!r} 0 {z_fill + 1.0!r}
create_box 2 box
lattice sc {LATTICE_SPACING ** -3!r}
region fill block 0 {lx!r} 0 {ly!r} 1.0 {z_fill!r} units box
create_atoms 1 region fill
displace_atoms all random 0.1 0.1 0.1 {seed + 4321} units box
set type 1 diameter 1.0
set type 1 density {6.0 / np.pi!r}
pair_style gran/{wall}
pair_coeff * *
neighbor 0.1 bin
neigh_modify delay 0 every 1 check yes exclude type 2 2
fix wall all wall/gran {wall} zplane 0.0 NULL
fix integrate all nve/sphere
fix g all gravity 1.0 vector 0.0 0.0 -1.0
timestep {dt!r}
thermo {int(round(fall_tau / dt))}
run {int(round(fall_tau / dt))}
region low block INF INF INF INF INF {BASE_TOP!r} units box
group low region low
set group low type 2
group base type 2
group flow type 1
unfix wall
unfix integrate
velocity base set 0 0 0
fix freeze base freeze
fix integrate flow nve/sphere
compute ke_flow flow ke
variable ke_per_grain equal c_ke_flow/count(flow)
thermo_style custom step atoms v_ke_per_grain
thermo {int(round(rest_tau / dt))}
run {int(round(rest_tau / dt))}
velocity all set 0 0 0
set group all omega 0 0 0
write_data pile.data
"""


def check_cache(folder, settings):
    """Keeps a cache folder to one set of run settings: writes settings.json on first use
    and refuses (SystemExit naming both) a later run with other settings."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "settings.json")
    if os.path.exists(path):
        with open(path) as f:
            old = json.load(f)
        if old != settings:
            raise SystemExit(f"vs_lammps: {folder} holds a run with other settings ({old}, asked {settings}): "
                             "give --cache another folder, or remove it")
    else:
        with open(path, "w") as f:
            json.dump(settings, f)


def make_lammps_pile(lmp, folder, lx, ly, height, seed, k_n, gamma_n, mu, dt):
    """pile.data in `folder`, made by LAMMPS (`lammps_pile_input`) unless it is there
    already; refuses a pile that did not settle (translational kinetic energy per
    mobile grain at the end >= SETTLE_KE, mg d) or lost a grain (one that fell through
    the base leaves the box: LAMMPS stops with 'Lost atoms')."""
    from jaxdem.scenes.chute import SETTLE_KE
    path = os.path.join(folder, "pile.data")
    if os.path.exists(path):
        return path
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, "in.pile"), "w") as f:
        f.write(lammps_pile_input(lx, ly, height, seed, k_n, gamma_n, mu, dt))
    proc = subprocess.run([lmp, "-in", "in.pile", "-log", "log.pile", "-screen", "none"], cwd=folder,
                          capture_output=True, text=True)
    log = open(os.path.join(folder, "log.pile")).read()
    if proc.returncode != 0 or not os.path.exists(path):
        raise RuntimeError(f"LAMMPS failed to make the pile:\n{log[-2000:]}")
    ke = [float(line.split()[2]) for line in log.splitlines() if re.match(r"\s*\d+\s+\d+\s+\S+\s*$", line)]
    if not ke or ke[-1] >= SETTLE_KE:
        os.replace(path, path + ".unsettled")
        raise RuntimeError(f"the LAMMPS pile did not settle: kinetic energy per grain {ke[-1:]} (threshold "
                           f"{SETTLE_KE}); {path}.unsettled kept")
    return path


def lammps_segment_input(k, theta, seg_steps, sample_every, z_base, k_n, gamma_n, mu, dt, data="pile.data",
                         tag=None):
    """The LAMMPS input of segment k of a long chute run: segment 0 reads `data`, the
    others the restart file of the one before (contact history included); each samples
    <v_x> of the flowing grains every `sample_every` steps (thermo), profiles by
    `fix ave/chunk` (slabs of 1 d from z_base, centre binning as jaxdem's profiles: number
    density and mean v_x, averaged over 100 samples 10 steps apart per 1000 steps) to
    prof{tag}.txt (tag: k by default), and ends in seg{tag}.restart."""
    tag = k if tag is None else tag
    if k == 0:
        head = lammps_hooke_pile(data, k_n, gamma_n, mu)
    else:
        head = LAMMPS_SPHERE_HEADER + f"read_restart seg{k - 1}.restart\n"
    return head + lammps_chute_fixes(theta) + f"""timestep {dt!r}
compute vx flow reduce ave vx
thermo_style custom step c_vx
thermo_modify format float %.10g
thermo {sample_every}
compute slabs flow chunk/atom bin/1d z {z_base!r} 1.0 units box
fix profiles flow ave/chunk 10 100 1000 slabs density/number vx file prof{tag}.txt
run {seg_steps}
write_restart seg{tag}.restart
"""


def thermo_rows(log):
    """(step, value) rows of a LAMMPS log's two-column thermo output."""
    rows = [line.split() for line in log.splitlines() if re.match(r"\s*\d+\s+[-+0-9.eE]+\s*$", line)]
    return [(int(a), float(b)) for a, b in rows]


def chunk_profiles(path):
    """{step: (slab centres, number density, mean v_x)} of a `fix ave/chunk` file."""
    out, lines = {}, [line.split() for line in open(path) if not line.startswith("#")]
    i = 0
    while i < len(lines):
        step, n = int(lines[i][0]), int(lines[i][1])
        rows = np.asarray(lines[i + 1:i + 1 + n], float)
        out[step] = (rows[:, 1], rows[:, 3], rows[:, 4])
        i += 1 + n
    return out


def long_lammps(lmp, folder, theta, steps, seg_steps, sample_every, z_base, k_n, gamma_n, mu, dt, cpu=None):
    """Runs the LAMMPS side of the long run segment by segment (resumable: a segment with
    its restart file and log is not rerun). Returns (series steps, <v_x>, profiles by
    step, wall seconds of the segments run now, atom-steps/s of those)."""
    wall, done_now = 0.0, 0
    for k in range(steps // seg_steps):
        if os.path.exists(os.path.join(folder, f"seg{k}.restart")) and os.path.exists(
                os.path.join(folder, f"log.seg{k}")):
            continue
        with open(os.path.join(folder, f"in.seg{k}"), "w") as f:
            f.write(lammps_segment_input(k, theta, seg_steps, sample_every, z_base, k_n, gamma_n, mu, dt))
        cmd = ([shutil.which("taskset"), "-c", str(cpu)] if cpu is not None else []) + [
            lmp, "-in", f"in.seg{k}", "-log", f"log.seg{k}.part", "-screen", "none"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
        wall += time.perf_counter() - t0
        log = open(os.path.join(folder, f"log.seg{k}.part")).read()
        if proc.returncode != 0:
            raise RuntimeError(f"LAMMPS segment {k} failed:\n{log[-2000:]}\n{proc.stderr[-1000:]}")
        os.replace(os.path.join(folder, f"log.seg{k}.part"), os.path.join(folder, f"log.seg{k}"))
        done_now += seg_steps
        print(f"vs_lammps --long: LAMMPS segment {k + 1}/{steps // seg_steps} done ({wall:.0f} s)", flush=True)
    series, profiles = {}, {}
    for k in range(steps // seg_steps):
        series.update(dict(thermo_rows(open(os.path.join(folder, f"log.seg{k}")).read())))
        profiles.update(chunk_profiles(os.path.join(folder, f"prof{k}.txt")))
    steps_at = np.asarray(sorted(s for s in series if s > 0))
    return steps_at, np.asarray([series[s] for s in steps_at]), profiles, wall, done_now


def jaxdem_command(args):
    """The `jaxdem` CLI as this interpreter's module (the repo's, installed or not)."""
    return [sys.executable, "-m", "jaxdem.app.cli"] + list(args)


def long_run(lmp, args):
    """The long run to steady state (`--long`): one LAMMPS-made pile (pile.data in the
    cache folder), LAMMPS (segments with restart files) and `jaxdem chute --from-data`
    (its run file, `--resume`d when interrupted) side by side, one core each where
    `taskset` is there; rerunning the command continues whichever is unfinished."""
    from jaxdem import io
    from jaxdem.scenes import chute as CH
    k_n, gamma_n, mu, dt = 2e5, 50.0, 0.5, args.dt or 2e-4
    folder = args.cache or os.path.join(CACHE, "vs_lammps_long")
    check_cache(folder, dict(theta=args.theta, lx=args.lx, ly=args.ly, height=args.height, seed=args.seed,
                             steps=args.steps, seg_steps=args.seg_steps, sample_every=args.sample_every, dt=dt))
    pile = make_lammps_pile(lmp, folder, args.lx, args.ly, args.height, args.seed, k_n, gamma_n, mu, dt)
    chute = CH.from_lammps_data(pile, 2, args.theta, k_n=k_n, gamma_n=gamma_n, mu=mu, dt=dt, integrator="lammps")
    n_flow = int(np.sum(~np.asarray(chute.state.frozen)))
    run_path = os.path.join(folder, "jaxdem_long.h5")
    pinned = shutil.which("taskset") is not None and (os.cpu_count() or 1) >= 2
    jax_proc = None
    if not (os.path.exists(run_path) and "summary" in io.read_run(run_path)):
        cli = (["chute", "--resume", run_path] if os.path.exists(run_path) else
               ["chute", "--from-data", pile, "--frozen-type", "2", "--theta", repr(args.theta), "--dt", repr(dt),
                "--k-n", repr(k_n), "--gamma-n", repr(gamma_n), "--mu", repr(mu), "--integrator", "lammps",
                "--steps", str(args.steps), "--sample-every", str(args.sample_every), "--out", run_path])
        cmd = (["taskset", "-c", "0"] if pinned else []) + jaxdem_command(cli + ["--json", "--quiet"])
        jax_log = open(os.path.join(folder, "jaxdem_long.out"), "a")
        jax_proc = subprocess.Popen(cmd, stdout=jax_log, stderr=subprocess.STDOUT)
        print(f"vs_lammps --long: jaxdem running ({' '.join(cli[:3])} ...), log {jax_log.name}", flush=True)
    try:
        steps_at, lmp_vx, lmp_prof, lmp_wall, lmp_done = long_lammps(
            lmp, folder, args.theta, args.steps, args.seg_steps, args.sample_every, chute.z_base, k_n, gamma_n, mu,
            dt, cpu=1 if pinned else None)
        if jax_proc is not None and jax_proc.wait() != 0:
            raise RuntimeError(f"jaxdem failed (rc {jax_proc.returncode}); see {folder}/jaxdem_long.out")
    except BaseException:
        if jax_proc is not None and jax_proc.poll() is None:
            jax_proc.terminate()  # the run file keeps its last checkpoint: rerun to resume
        raise
    run = io.read_run(run_path)
    timing = os.path.join(folder, "timing.json")
    times = json.load(open(timing)) if os.path.exists(timing) else {}
    if lmp_done:
        times["lammps"] = dict(wall_s=lmp_wall, steps=lmp_done)
    if jax_proc is not None:
        times["jaxdem"] = dict(particle_steps_per_s=run["summary"]["particle_steps_per_s"])
    write_json(timing, times)
    return long_summary(args, chute, n_flow, run, steps_at, lmp_vx, lmp_prof, times, dt)


def series_statistics(time_tau, vx, first, h):
    """Steady-window statistics of a <v_x> series from sample `first` on: mean, its
    standard error from 8 block means, the drift over the window (`relative_drift`, with
    its 95% half-width) and the flow times h / <v_x> the run lasted."""
    from jaxdem import analysis as M
    t, v = np.asarray(time_tau, float), np.asarray(vx, float)
    blocks = [b.mean() for b in np.array_split(v[first:], 8)]
    mean, sem = M.mean_and_error(blocks)
    drift, drift_err, _, _ = M.relative_drift(t[first:], v[first:], t[-1] - t[first - 1])
    return dict(mean=mean, sem=sem, drift=drift, drift_error=drift_err, flow_times=float(t[-1] * mean / h))


def long_summary(args, chute, n_flow, run, steps_at, lmp_vx, lmp_prof, times, dt):
    from jaxdem import analysis as M
    summary = run["summary"]
    jt, jv = np.asarray(run["series"]["time"]), np.asarray(run["series"]["mean_vx"])
    lt = steps_at * dt
    first = len(jv) // 2
    h = float(summary["h"])
    z = np.asarray(summary["z"])
    lmp_phi_z, lmp_vx_z = _on_grid(lmp_prof, steps_at[-1] // 2, z, chute.z_base)
    bulk_phi = {}
    for name, phi in (("jaxdem", np.asarray(summary["phi"])), ("lammps", lmp_phi_z)):
        _, surface = M.pile_extent(dict(z=z, phi=phi))
        bulk_phi[name] = float(np.mean(phi[M.bulk_slice(dict(z=z), chute.z_base, surface - chute.z_base)]))
    out = dict(theta=args.theta, lx=args.lx, ly=args.ly, h=h, n_grains=n_flow, steps=args.steps, dt=dt,
               sample_every=args.sample_every, z_base=chute.z_base,
               jaxdem=dict(series_statistics(jt, jv, first, h), regime=summary["regime"],
                           regime_reason=summary["regime_reason"], phi_bulk=bulk_phi["jaxdem"],
                           series=jv.tolist(), vx=summary["vx"], phi=summary["phi"], **times.get("jaxdem", {})),
               lammps=dict(series_statistics(lt, lmp_vx, first, h), phi_bulk=bulk_phi["lammps"],
                           series=lmp_vx.tolist(), vx=lmp_vx_z.tolist(), phi=lmp_phi_z.tolist(),
                           **times.get("lammps", {})),
               z=z.tolist(), machine=f"{platform.machine()}, {os.cpu_count()} cores")
    return out


def report_long(out, results):
    """vs_lammps_long.md under `results` from a long run's results; returns its text."""
    j, lm = out["jaxdem"], out["lammps"]
    tau = out["steps"] * out["dt"]
    diff = j["mean"] - lm["mean"]
    lines = [f"# Long run to steady flow, same LAMMPS-made pile: theta = {out['theta']:g}, "
             f"{out['lx']:g} x {out['ly']:g} d, h = {out['h']:.1f} d, {out['n_grains']} flowing grains, "
             f"{out['steps']} steps of {out['dt']:g} tau ({tau:g} tau)", "",
             f"Machine: {out['machine']}. `python experiments/vs_lammps.py --long` (resumable: rerun to continue). "
             "The pile: made by LAMMPS (`lammps_pile_input`: lattice, fall onto a flat wall, the bottom grains "
             "frozen as the base), read by jaxdem with `jaxdem chute --from-data pile.data --frozen-type 2`; "
             "jaxdem float32, `integrator=lammps`; both the reference grain (k_n = 2e5, gamma_n = 50, mu = 0.5). "
             "Window: the second half of the run; standard errors from 8 block means; drift: the change the "
             "window's least-squares slope implies (95% half-width, `analysis.relative_drift`). Both codes ran "
             "at once on one core each beside other work: throughput is `experiments/bench_ensemble.py`'s "
             "subject, not this run's.", ""]
    lines += table(["", "jaxdem", "LAMMPS", "difference"], [
        ["steady <v_x> (d/tau)", f"{j['mean']:.4f} +- {j['sem']:.4f}", f"{lm['mean']:.4f} +- {lm['sem']:.4f}",
         f"{diff:+.4f} ({100 * diff / lm['mean']:+.1f}%; {abs(diff) / np.hypot(j['sem'], lm['sem']):.1f} sigma)"],
        ["drift over the window", f"{100 * j['drift']:+.1f}% +- {100 * j['drift_error']:.1f}%",
         f"{100 * lm['drift']:+.1f}% +- {100 * lm['drift_error']:.1f}%", ""],
        ["flow times h/<v_x> run", f"{j['flow_times']:.0f}", f"{lm['flow_times']:.0f}", ""],
        ["regime (jaxdem: `analysis.steady_flow`)", j["regime"], "(no stresses: drift and duration above)", ""],
        ["phi bulk", f"{j['phi_bulk']:.4f}", f"{lm['phi_bulk']:.4f}", f"{j['phi_bulk'] - lm['phi_bulk']:+.4f}"]])
    lines += ["", f"jaxdem regime reason: {j['regime_reason']}", ""]
    n_win = max(len(j["series"]) // 10, 1)
    per = lambda s: ", ".join(f"{np.mean(s[i:i + n_win]):.2f}" for i in range(0, len(s), n_win))
    lines += [f"<v_x> per {n_win * out['sample_every'] * out['dt']:g} tau: jaxdem {per(j['series'])}; "
              f"LAMMPS {per(lm['series'])}", ""]
    z = out["z"]
    top = max(k for k in range(len(z)) if lm["phi"][k] > 0.5 * max(lm["phi"]))
    lines += table(["z - z_base (d)", "v_x jaxdem", "v_x LAMMPS", "phi jaxdem", "phi LAMMPS"], [
        [f"{z[k] - out['z_base']:.1f}", f"{j['vx'][k]:.4f}", f"{lm['vx'][k]:.4f}", f"{j['phi'][k]:.3f}",
         f"{lm['phi'][k]:.3f}"] for k in range(top + 1)])
    return write_text(results_path("vs_lammps_long.md", results), "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- same-pile ensembles

PERTURBATION_TEMPERATURE = 1e-12  # mg d: LAMMPS `velocity create` of a realisation, v_rms ~ 1e-6 d/tau


def realisation_files(lmp, folder, n, seed):
    """pile{r}.data, r < n, in `folder`: pile.data with the flowing grains' velocities set
    by LAMMPS (`velocity flow create`, gaussian, zero total momentum, seed 1000 + 10 seed
    + r) at PERTURBATION_TEMPERATURE: realisations that start from the same pile and
    decorrelate in the chaotic flow within a few tau."""
    files = []
    for r in range(n):
        name = f"pile{r}.data"
        if not os.path.exists(os.path.join(folder, name)):
            script = (LAMMPS_SPHERE_HEADER + "read_data pile.data\ngroup flow type 1\n"
                      f"velocity flow create {PERTURBATION_TEMPERATURE!r} {1000 + 10 * seed + r} dist gaussian "
                      f"mom yes rot no\nwrite_data {name}\n")
            with open(os.path.join(folder, f"in.pile{r}"), "w") as f:
                f.write(script)
            subprocess.run([lmp, "-in", f"in.pile{r}", "-log", "none", "-screen", "none"], cwd=folder, check=True)
        files.append(os.path.join(folder, name))
    return files


def per_tau(time_tau, series, duration):
    """Means of a series over each tau (0, 1], (1, 2], ... up to `duration`."""
    t, x = np.asarray(time_tau, float), np.asarray(series, float)
    return np.asarray([x[(t > k - 1e-9) & (t <= k + 1 + 1e-9)].mean() for k in range(int(round(duration)))])


def _cached(path, compute):
    """compute() -> JSON-able dict, kept at `path` (a rerun reads it instead)."""
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    out = compute()
    write_json(path, out)
    return out


def _on_grid(prof, steps_from, z, z_base):
    """A LAMMPS `fix ave/chunk` run's number density and mean v_x averaged over its
    outputs after step `steps_from`, on jaxdem's slabs z (centres z_base + (i + 1/2) d):
    (phi = n pi / 6 for unit grains, v_x)."""
    steps_in = [s for s in prof if s > steps_from]
    n = np.sum([prof[s][1] for s in steps_in], axis=0)
    vx = np.sum([prof[s][1] * prof[s][2] for s in steps_in], axis=0) / np.maximum(n, 1e-300)
    at = np.rint(prof[steps_in[0]][0] - z_base - 0.5).astype(int)
    ok = (at >= 0) & (at < len(z))
    v_z, phi_z = np.zeros(len(z)), np.zeros(len(z))
    v_z[at[ok]], phi_z[at[ok]] = vx[ok], (n / len(steps_in) * np.pi / 6.0)[ok]
    return phi_z, v_z


def same_pile(lmp, args):
    """The same-pile ensemble comparison (`--same-pile R`): a LAMMPS-made pile, R
    realisations of it (`realisation_files`), each run by LAMMPS and by jaxdem (one
    compiled `run_chute` ensemble of the R members, `integrator=lammps`, in float32, compensated float32 and
    in float64) for --steps from the same files. Each code's results are cached in the
    folder (a rerun only reports). Returns the series, per-tau and window means and the
    profiles of each."""
    import jax
    import jax.numpy as jnp
    from jaxdem.app import chute_run as CR
    from jaxdem.scenes import chute as CH
    k_n, gamma_n, mu, dt = 2e5, 50.0, 0.5, args.dt or 1e-4
    folder = args.cache or os.path.join(CACHE, "vs_lammps_same_pile")
    check_cache(folder, dict(lx=args.lx, ly=args.ly, height=args.height, seed=args.seed, dt=dt))
    make_lammps_pile(lmp, folder, args.lx, args.ly, args.height, args.seed, k_n, gamma_n, mu, dt)
    files = realisation_files(lmp, folder, args.same_pile, args.seed)
    material = dict(k_n=k_n, gamma_n=gamma_n, mu=mu, dt=dt, integrator="lammps")
    first = CH.from_lammps_data(files[0], 2, args.theta, **material)
    z_base, n_flow = first.z_base, int(np.sum(~np.asarray(first.state.frozen)))
    z = z_base + np.arange(int(np.ceil(first.scene.box[2] + 2.0))) + 0.5  # run_chute's slabs (dz = 1)
    duration = args.steps * dt
    times = dt * args.sample_every * np.arange(1, args.steps // args.sample_every + 1)
    half = len(times) // 2
    tag = f"theta{args.theta:g}_R{len(files)}_steps{args.steps}_every{args.sample_every}"

    def summary(series, vx, phi):
        series = np.asarray(series)
        return dict(per_tau=[per_tau(times, x, duration).tolist() for x in series],
                    window=np.mean(series[:, half:], 1).tolist(), series=series.tolist(),
                    vx=np.asarray(vx).tolist(), phi=np.asarray(phi).tolist())

    def lammps():
        series, vx, phi = [], [], []
        for r, f in enumerate(files):
            with open(os.path.join(folder, f"in.r{r}"), "w") as fh:
                fh.write(lammps_segment_input(0, args.theta, args.steps, args.sample_every, z_base, k_n, gamma_n,
                                              mu, dt, data=os.path.basename(f), tag=f"r{r}"))
            proc = subprocess.run([lmp, "-in", f"in.r{r}", "-log", f"log.r{r}", "-screen", "none"], cwd=folder,
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"LAMMPS realisation {r} failed: {proc.stderr[-1000:]}")
            rows = [row for row in thermo_rows(open(os.path.join(folder, f"log.r{r}")).read()) if row[0] > 0]
            series.append([v for _, v in rows])
            p, v = _on_grid(chunk_profiles(os.path.join(folder, f"profr{r}.txt")), args.steps // 2, z, z_base)
            phi.append(p)
            vx.append(v)
            print(f"vs_lammps --same-pile: LAMMPS realisation {r + 1}/{len(files)} done", flush=True)
        return summary(series, vx, phi)

    def jaxdem(float64, compensated=False):
        jax.config.update("jax_enable_x64", float64)
        try:
            dtype = jnp.float64 if float64 else jnp.float32
            chutes = [CH.from_lammps_data(f, 2, args.theta, dtype=dtype, compensated_positions=compensated,
                                          **material) for f in files]
            res = CR.run_chute(chutes[0], args.steps, sample_every=args.sample_every, seeds=chutes[1:])
        finally:
            jax.config.update("jax_enable_x64", False)
        print(f"vs_lammps --same-pile: jaxdem float{64 if float64 else 32}{' compensated' if compensated else ''} "
              "ensemble done", flush=True)
        return summary(np.asarray(res["series"]["mean_vx"]).T, res["profiles"]["vx"], res["profiles"]["phi"])

    runs = dict(lammps=_cached(os.path.join(folder, f"lammps_{tag}.json"), lammps))
    for bits in (32, 64):
        runs[f"jaxdem_float{bits}"] = _cached(os.path.join(folder, f"jaxdem_float{bits}_{tag}.json"),
                                              lambda bits=bits: jaxdem(bits == 64))
    runs["jaxdem_float32_compensated"] = _cached(os.path.join(folder, f"jaxdem_float32_compensated_{tag}.json"),
                                                 lambda: jaxdem(False, compensated=True))
    return dict(theta=args.theta, lx=args.lx, ly=args.ly, h=float(first.config.height), n_grains=n_flow,
                realisations=len(files), steps=args.steps, dt=dt, sample_every=args.sample_every, z_base=z_base,
                z=z.tolist(), machine=f"{platform.machine()}, {os.cpu_count()} cores", **runs)


def report_same_pile(out, results):
    """vs_lammps_same_pile.md under `results` from a same-pile comparison; returns its text."""
    R = out["realisations"]
    names = (("jaxdem_float32", "jaxdem float32"), ("jaxdem_float32_compensated", "jaxdem float32 compensated"),
             ("jaxdem_float64", "jaxdem float64"), ("lammps", "LAMMPS"))
    runs = {key: out[key] for key, _ in names}
    per = {key: np.asarray(r["per_tau"]) for key, r in runs.items()}
    mean = {key: a.mean(0) for key, a in per.items()}
    spread = {key: a.std(0, ddof=1) for key, a in per.items()}

    def versus(key, k):  # difference from LAMMPS over its standard error
        se = np.hypot(spread[key][k], spread["lammps"][k]) / np.sqrt(R)
        d = mean[key][k] - mean["lammps"][k]
        return f"{d:+.4f} ({d / se:+.1f})" if se > 0 else f"{d:+.4f}"

    lines = [f"# The same LAMMPS-made pile in both codes, as ensembles: theta = {out['theta']:g}, "
             f"{out['lx']:g} x {out['ly']:g} d, h = {out['h']:.1f} d, {out['n_grains']} flowing grains, "
             f"{R} realisations, {out['steps']} steps of {out['dt']:g} tau", "",
             f"Machine: {out['machine']}. `python experiments/vs_lammps.py --same-pile {R}` (each code's results "
             "cached under experiments/results/cache/vs_lammps_same_pile/). The pile: made by LAMMPS "
             "(`lammps_pile_input`: a lattice falls onto a flat wall, the grains below 1.2 d become the frozen "
             "base); realisation r: its flowing grains given LAMMPS `velocity create` velocities at "
             f"T = {PERTURBATION_TEMPERATURE:g} (v_rms ~ 1e-6 d/tau, seed per r), written as pile{{r}}.data. "
             "LAMMPS (`gran/hooke/history`, `fix freeze` base) and jaxdem (`chute.from_lammps_data`, "
             "`integrator=lammps`, one compiled ensemble of the realisations, float32, float32 with compensated "
             "positions (`--compensated-positions`) and float64) run each "
             "file; reference grain (k_n = 2e5, gamma_n = 50, mu = 0.5). Spread: the standard deviation over "
             "the realisations; a difference is jaxdem - LAMMPS, in brackets over its standard error "
             "sqrt((s_jaxdem^2 + s_LAMMPS^2) / R). That error treats the realisations as independent samples: "
             "they are perturbations of one pile, a bundle that stays narrow (small spread) for the first "
             "~10 tau while it decorrelates, so there a difference of several such errors between the codes' "
             "bundles does not by itself mean different physics; the same-start table shows where the two "
             "codes' trajectories part.", ""]
    series = {key: np.asarray(r["series"]) for key, r in runs.items()}
    lines += ["Same start, same steps: the largest difference over the realisations of <v_x> (d/tau) from "
              "LAMMPS's, at the first samples (every "
              f"{out['sample_every']} steps):", ""]
    n_show = min(8, series["lammps"].shape[1])
    lines += table(["step"] + [f"{label}" for key, label in names[:3]],
                   [[(k + 1) * out["sample_every"]] + [f"{np.abs(series[key][:, k] - series['lammps'][:, k]).max():.1e}"
                                                      for key, _ in names[:3]] for k in range(n_show)])
    lines += ["", "Mean x velocity of the flowing grains per tau (d/tau): mean over the realisations (spread):", ""]
    lines += table(["tau"] + [label for _, label in names] + [f"{label[7:]} - LAMMPS" for _, label in names[:3]],
                   [[f"{k}-{k + 1}"] + [f"{mean[key][k]:.4f} ({spread[key][k]:.4f})" for key, _ in names]
                    + [versus(key, k) for key, _ in names[:3]] for k in range(len(mean["lammps"]))])
    half = out["steps"] * out["dt"] / 2
    window = {key: np.asarray(r["window"]) for key, r in runs.items()}
    w_mean = {key: w.mean() for key, w in window.items()}
    w_se = {key: np.hypot(w.std(ddof=1), window["lammps"].std(ddof=1)) / np.sqrt(R) for key, w in window.items()}
    lines += ["", f"Second half ({half:g}-{2 * half:g} tau), <v_x> per realisation averaged: "
              + "; ".join(f"{label} {w_mean[key]:.4f} (spread {window[key].std(ddof=1):.4f})"
                          for key, label in names) + ". Differences from LAMMPS: "
              + "; ".join(f"{label} {w_mean[key] - w_mean['lammps']:+.4f} d/tau "
                          f"({100 * (w_mean[key] / w_mean['lammps'] - 1):+.1f}%, "
                          f"{(w_mean[key] - w_mean['lammps']) / w_se[key]:+.1f} standard errors)"
                          for key, label in names[:3]) + ".", "",
              "Profiles over the second half, mean over the realisations (spread):", ""]
    prof = {key: (np.asarray(r["vx"]), np.asarray(r["phi"])) for key, r in runs.items()}
    z = out["z"]
    phi_l = prof["lammps"][1].mean(0)
    top = max(k for k in range(len(z)) if phi_l[k] > 0.5 * phi_l.max())
    cell = lambda a, k, f: f"{a[:, k].mean():{f}} ({a[:, k].std(ddof=1):{f}})"
    lines += table(["z - z_base (d)"] + [f"v_x {label}" for _, label in names] + [f"phi {label}" for _, label in names],
                   [[f"{z[k] - out['z_base']:.1f}"] + [cell(prof[key][0], k, ".4f") for key, _ in names]
                    + [cell(prof[key][1], k, ".3f") for key, _ in names] for k in range(top + 1)])
    return write_text(results_path("vs_lammps_same_pile.md", results), "\n".join(lines) + "\n")

if __name__ == "__main__":
    main()
