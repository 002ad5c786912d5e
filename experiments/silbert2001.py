"""Silbert et al. (2001) chute flow: velocity profiles and Bagnold fits at several tilt
angles, <v> against h^(3/2) at fixed theta, and the regime map theta_r(h).

Each height is one settled pile; all its tilt angles run as one vmapped ensemble (one
compiled call). Writes experiments/results/silbert2001.{md,json} and PNG figures.

    python experiments/silbert2001.py            # quick sizes (time stated in the .md)
    python experiments/silbert2001.py --full     # Silbert's 20 x 10 box, longer runs
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from jaxdem import chute as CH

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")

QUICK = dict(lx=10.0, ly=5.0, heights=(8.0, 12.0, 16.0), thetas=(20.0, 22.0, 24.0, 26.0),
             theta_fixed=24.0, steps=100_000, settle=100_000)
FULL = dict(lx=20.0, ly=10.0, heights=(10.0, 15.0, 20.0, 30.0, 40.0),
            thetas=(18.0, 19.0, 20.0, 21.0, 22.0, 23.0, 24.0, 25.0, 26.0), theta_fixed=24.0, steps=1_000_000,
            settle=200_000)


def run_height(h, cfg, sample_every):
    chute = CH.build(CH.ChuteConfig(theta=cfg["thetas"][0], height=h, lx=cfg["lx"], ly=cfg["ly"]),
                     settle_steps=cfg["settle"])
    t0 = time.perf_counter()
    res = CH.run_chute(chute, cfg["steps"], sample_every=sample_every, thetas=list(cfg["thetas"]), progress=True)
    wall = time.perf_counter() - t0
    return chute, res, wall


def theta_r(thetas, regimes):
    """Angle below which flow stops: midpoint between the steepest 'no_flow' angle and the
    next steeper angle (None if no member stopped or all stopped)."""
    stopped = [t for t, r in zip(thetas, regimes) if r == "no_flow"]
    flowing = [t for t, r in zip(thetas, regimes) if r != "no_flow"]
    if not stopped or not flowing:
        return None
    above = [t for t in flowing if t > max(stopped)]
    return None if not above else 0.5 * (max(stopped) + min(above))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="Silbert's box and run lengths (hours on 2 cores)")
    ap.add_argument("--sample-every", type=int, default=1000)
    ap.add_argument("--replot", metavar="JSON", help="only redraw the figures of a results .json")
    args = ap.parse_args()
    if args.replot:
        with open(args.replot) as f:
            out = json.load(f)
        out["runs"] = {float(h): r for h, r in out["runs"].items()}
        plot(out, os.path.splitext(args.replot)[0])
        return
    cfg = FULL if args.full else QUICK
    os.makedirs(RESULTS, exist_ok=True)
    t_start = time.perf_counter()
    runs = {}
    for h in cfg["heights"]:
        chute, res, wall = run_height(h, cfg, args.sample_every)
        runs[h] = dict(theta=list(cfg["thetas"]), regime=res["regime"], mean_vx=res["mean_vx"], h=res["h"],
                       phi_bulk=res["phi_bulk"], stress_ratio=res["stress_ratio"], bagnold_A=res["bagnold_A"],
                       bagnold_r2=res["bagnold_r2"], z=res["profiles"]["z"].tolist(),
                       vx=res["profiles"]["vx"].tolist(), phi=res["profiles"]["phi"].tolist(),
                       n_grains=res["n_mobile"], particle_steps_per_s=res["particle_steps_per_s"], wall_s=wall)
        print(f"h = {h}: {res['regime']}  <v> = {np.round(res['mean_vx'], 3)}", flush=True)
    total = time.perf_counter() - t_start
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}"
    out = dict(config={k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()}, runs=runs,
               theta_r={h: theta_r(r["theta"], r["regime"]) for h, r in runs.items()}, total_s=total, machine=machine)
    name = "silbert2001_full" if args.full else "silbert2001"
    with open(os.path.join(RESULTS, name + ".json"), "w") as f:
        json.dump(CH._jsonable(out), f, indent=1)
    write_table(out, os.path.join(RESULTS, name + ".md"))
    plot(out, os.path.join(RESULTS, name))
    print(open(os.path.join(RESULTS, name + ".md")).read())


def write_table(out, path):
    cfg = out["config"]
    lines = [f"# Silbert (2001) chute: {cfg['lx']:g} x {cfg['ly']:g} d, rough base, reference grain, "
             f"{cfg['steps']} steps (dt = 1e-4, profiles averaged over the second half)",
             "", f"Machine: {out['machine']}; total {out['total_s'] / 60:.1f} min "
             "(`python experiments/silbert2001.py`).", "",
             "| h | theta | regime | <v_x> (d/tau) | h measured | phi bulk | -sigma_xz/sigma_zz | tan theta | Bagnold A | R^2 |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for h, r in out["runs"].items():
        for b, th in enumerate(r["theta"]):
            f = lambda v, p=3: "-" if v is None or not np.isfinite(v) else f"{v:.{p}f}"
            lines.append(f"| {h:g} | {th:g} | {r['regime'][b]} | {f(r['mean_vx'][b])} | {f(r['h'][b], 1)} | "
                         f"{f(r['phi_bulk'][b])} | {f(r['stress_ratio'][b])} | {np.tan(np.deg2rad(th)):.3f} | "
                         f"{f(r['bagnold_A'][b], 4)} | {f(r['bagnold_r2'][b])} |")
    lines += ["", "theta_r(h) (midpoint between the steepest stopped and the next flowing angle): " +
              ", ".join(f"h = {h:g}: {'-' if t is None else f'{t:.1f} deg'}" for h, t in out["theta_r"].items()), ""]
    with open(path, "w") as f:
        f.write("\n".join(lines))


def plot(out, stem):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    runs, cfg = out["runs"], out["config"]
    h_ref = max(runs)
    r = runs[h_ref]
    fig, ax = plt.subplots(figsize=(5, 4))
    z = np.asarray(r["z"])
    for b, th in enumerate(r["theta"]):
        if r["regime"][b] == "no_flow":
            continue
        inside = np.asarray(r["phi"][b]) > 0.05  # slabs with grains
        (line,) = ax.plot(np.asarray(r["vx"][b])[inside], z[inside], ".", label=f"{th:g} deg ({r['regime'][b]})")
        a, hh = r["bagnold_A"][b], r["h"][b]
        if a is not None and np.isfinite(a):
            zz = np.linspace(0, hh, 100)
            ax.plot(a * (hh ** 1.5 - (hh - zz) ** 1.5), zz, "-", color=line.get_color())
    ax.set(xlabel="v_x (d/tau)", ylabel="z (d)", title=f"h = {h_ref:g}: profiles and Bagnold fits", ylim=(0, h_ref + 3))
    ax.legend(fontsize=7)
    fig.tight_layout(); fig.savefig(stem + "_profiles.png", dpi=120); plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4))
    th0 = cfg["theta_fixed"]
    hs, vs = [], []
    for h, rr in runs.items():
        b = rr["theta"].index(th0)
        if rr["regime"][b] != "no_flow":
            hs.append(rr["h"][b]); vs.append(rr["mean_vx"][b])
    ax.plot(np.asarray(hs) ** 1.5, vs, "o")
    ax.set(xlabel="h^(3/2) (d^(3/2), h measured)", ylabel="<v_x> (d/tau)", title=f"theta = {th0:g} deg")
    fig.tight_layout(); fig.savefig(stem + "_v_vs_h.png", dpi=120); plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4))
    style = {"no_flow": ("s", "gray"), "steady": ("o", "tab:blue"), "accelerating": ("^", "tab:red"),
             "transient": ("d", "tab:orange")}
    for h, rr in runs.items():
        for th, reg in zip(rr["theta"], rr["regime"]):
            m, c = style[reg]
            ax.plot(th, h, m, color=c, label=reg)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    ax.legend(uniq.values(), uniq.keys(), fontsize=7)
    ax.set(xlabel="theta (deg)", ylabel="h (d)", title="regime map")
    fig.tight_layout(); fig.savefig(stem + "_regimes.png", dpi=120); plt.close(fig)


if __name__ == "__main__":
    main()
