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

    python experiments/vs_lammps.py [--theta 24 --height 10 --lx 10 --ly 5 --steps 200000]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import RESULTS, lammps_chute_fixes, lammps_hooke_pile, results_path, table, write_json, write_text  # noqa: E402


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
    ap.add_argument("--theta", type=float, default=24.0)
    ap.add_argument("--height", type=float, default=10.0)
    ap.add_argument("--lx", type=float, default=10.0)
    ap.add_argument("--ly", type=float, default=5.0)
    ap.add_argument("--steps", type=int, default=200_000)
    ap.add_argument("--sample-every", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", metavar="JSON", help="only rewrite the .md from a saved results .json")
    ap.add_argument("--results", default=RESULTS, help="folder for vs_lammps.{md,json}")
    args = ap.parse_args()
    if args.report:
        with open(args.report) as f:
            print(report(json.load(f), args.results))
        return
    lmp = shutil.which("lmp") or shutil.which("lmp_serial")
    if lmp is None:
        print("vs_lammps: `lmp` not found (apt-get install -y lammps); skipped")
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


if __name__ == "__main__":
    main()
