"""Hopper discharge against orifice diameter, and the Beverloo fit.

A silo of diameter D = 14 d over a 30 deg cone (half-angle from the vertical), N = 2000
monodisperse grains poured all at once and settled with the orifice closed, then opened
and run with recycling (discharged grains back on top at rest: a steady fill) for
T = 25 tau. Orifices d_o = 3.5, 4.5, 5.5, 6.5 d (D / d_o >= 2.1). Material: Hooke
k_n = 2e4 (a tenth of the chute's grain: discharge is a hard-grain flow, overlaps stay
below 1e-3 d), gamma_n = 15.8 (the chute grain's restitution, e_n = 0.88), k_t = 2/7 k_n,
mu = 0.5, dt = 4e-4 (t_c / 28). Each rate (`scenes.discharge.measure`: after the first
discharge and the first 20% of the rest, error from 8 blocks) in mass per tau; the
bulk density rho_b = phi_bulk (6/pi) (grain density of a unit sphere of mass 1) from the
settled fill of each hopper; `analysis.beverloo_fit` gives C and k of
W = C rho_b sqrt(g) (D - k d)^(5/2). Clogged runs (`analysis.clogged`) are reported and
left out of the fit.

Results per orifice are cached (experiments/results/cache/hopper_beverloo_*.json) so an
interrupted run resumes. Writes experiments/results/hopper_beverloo.{json,md,png}.

Run: python experiments/hopper_beverloo.py [--results DIR] [--quick]   (~25 min on 2 cores;
--quick: 2 orifices, N = 600, D = 9, 8 tau: a smoke run, not a measurement)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import CACHE, machine_info, machine_lines, results_path, table, write_json, write_text  # noqa: E402

from jaxdem import analysis as A  # noqa: E402
from jaxdem.scenes import container as P  # noqa: E402
from jaxdem.scenes import discharge as D  # noqa: E402

MATERIAL = dict(k_n=2e4, gamma_n=15.8, mu=0.5, dt=4e-4)
FULL = dict(diameter=14.0, n=2000, orifices=(3.5, 4.5, 5.5, 6.5), time=25.0)
QUICK = dict(diameter=9.0, n=600, orifices=(3.5, 4.5), time=8.0)
HALF_ANGLE = 30.0
GRAIN_DENSITY = 6.0 / np.pi  # m / d^3 of a unit sphere of mass 1


def one(setup, orifice, cache):
    path = os.path.join(cache, f"hopper_beverloo_D{setup['diameter']:g}_n{setup['n']}_o{orifice:g}"
                               f"_T{setup['time']:g}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    t0 = time.time()
    pack = P.build(P.PackConfig("hopper", n=setup["n"], diameter=setup["diameter"], orifice=orifice,
                                half_angle=HALF_ANGLE), **MATERIAL)
    t1 = time.time()
    run = D.discharge(pack, setup["time"], interval=0.1, mode="recycle")
    m = D.measure(run)
    m.update(settled=pack.settled, settled_reason=pack.reason, settle_s=t1 - t0, discharge_s=time.time() - t1)
    write_json(path, m)
    with open(path) as f:
        return json.load(f)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default=None, help="folder for the results (default experiments/results)")
    ap.add_argument("--quick", action="store_true", help="small smoke run (not a measurement)")
    args = ap.parse_args()
    setup = QUICK if args.quick else FULL
    machine = machine_info()
    cache = os.path.join(args.results, "cache") if args.results else CACHE
    os.makedirs(cache, exist_ok=True)
    rows = []
    for orifice in setup["orifices"]:
        m = one(setup, orifice, cache)
        rows.append(m)
        print(f"d_o = {orifice:g}: rate {m['rate']:.4g} +- {m['rate_sem']:.2g} grains/tau, clogged {m['clogged']}, "
              f"phi_bulk {m['phi_bulk']}, {m['settle_s'] + m['discharge_s']:.0f} s", flush=True)
    flowing = [m for m in rows if m["clogged"] is False and m["rate"] and m["rate_sem"]]
    phi = np.nanmean([np.nan if m["phi_bulk"] is None else m["phi_bulk"] for m in rows])
    fit = None
    if len(flowing) >= 2 and np.isfinite(phi):
        fit = A.beverloo_fit([m["orifice"] for m in flowing], [m["mass_rate"] for m in flowing],
                             [m["mass_rate_sem"] for m in flowing], rho_b=phi * GRAIN_DENSITY)
    name = "hopper_beverloo" + ("_quick" if args.quick else "")
    write_json(results_path(f"{name}.json", args.results),
               dict(machine=machine, setup=setup, material=MATERIAL, half_angle=HALF_ANGLE, runs=rows, fit=fit,
                    phi_bulk_mean=phi))
    lines = [f"# Hopper discharge and the Beverloo fit ({'quick smoke run' if args.quick else 'measurement'})", "",
             f"Silo D = {setup['diameter']:g} d over a {HALF_ANGLE:g} deg cone, N = {setup['n']}, recycled, "
             f"{setup['time']:g} tau after opening; Hooke k_n = {MATERIAL['k_n']:g}, gamma_n = "
             f"{MATERIAL['gamma_n']:g}, mu = {MATERIAL['mu']:g}, dt = {MATERIAL['dt']:g}. Rates after the first "
             "discharge and the first 20% of the rest, +- one standard error from 8 blocks. "
             "`python experiments/hopper_beverloo.py` regenerates this file.", "",
             *machine_lines(machine), ""]
    lines += table(["d_o (d)", "rate (grains/tau)", "W (m/tau)", "discharged", "clogged", "phi_bulk",
                    "settled", "wall s"],
                   [[f"{m['orifice']:g}", f"{m['rate']:.4g} +- {m['rate_sem']:.2g}",
                     f"{m['mass_rate']:.4g} +- {m['mass_rate_sem']:.2g}", m["n_discharged"], m["clogged"],
                     "n/a" if m["phi_bulk"] is None else f"{m['phi_bulk']:.3f}", m["settled"],
                     f"{m['settle_s'] + m['discharge_s']:.0f}"] for m in rows])
    lines.append("")
    if fit is None:
        lines.append("No Beverloo fit: fewer than 2 flowing runs or no bulk packing fraction.")
    else:
        lines.append(f"Beverloo fit over {fit['points']} flowing runs (rho_b = {phi:.3f} x 6/pi): "
                     f"C = {fit['C']:.3f} +- {fit['C_err']:.3f}, k = {fit['k']:.2f} +- {fit['k_err']:.2f}, "
                     f"reduced chi^2 = {fit['chi2_dof']:.3g} (experiments on glass beads and sand: C about "
                     "0.55-0.65, k 1.3-2.9).")
    text = write_text(results_path(f"{name}.md", args.results), "\n".join(lines) + "\n")
    print(text)
    from jaxdem.app.plot import pyplot
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 4))
    do = np.array([m["orifice"] for m in rows])
    ax.errorbar(do, [m["mass_rate"] for m in rows], [m["mass_rate_sem"] for m in rows], fmt="ko", label="jaxdem")
    if fit is not None:
        dd = np.linspace(fit["k"] + 0.01, do.max() * 1.05, 100)
        ax.plot(dd, fit["C"] * phi * GRAIN_DENSITY * (dd - fit["k"]) ** 2.5, "r-",
                label=f"Beverloo C = {fit['C']:.3f}, k = {fit['k']:.2f}")
    ax.set(xlabel="orifice d_o (d)", ylabel="W (m/tau)", title=f"hopper D = {setup['diameter']:g} d")
    ax.legend()
    fig.tight_layout()
    fig.savefig(results_path(f"{name}.png", args.results), dpi=120)


if __name__ == "__main__":
    main()
