"""Packings poured under gravity against friction, restitution and hardness (Silbert et
al. 2002, "Geometry of frictionless and frictional sphere packings").

N = 500 unit grains filled all at once (`jaxdem pack`'s loose lattice) into a periodic
7 x 7 d box over a floor, in float64, and settled (`jaxdem pack`'s criterion:
translational kinetic energy per grain below 0.4 of the elastic energy of a contact
carrying one grain's weight, 0.2 (m g)^2 / k_n: 1e-6 mg d at k_n = 2e5; at most 150 tau)
for the talk's sets (mu, e_n) = (0.5, 0.88), (0.5, 0.5), (0.5, 0.26), (10, 0.26) and
frictionless (mu = 0, no tangential force), at k_n = 2e5; and, at e_n = 0.88, the
frictional (mu = 0.5) and frictionless grain at k_n = 2e3, 2e4, 2e5, 2e6 (three decades).
gamma_n from e_n by the Hooke closed form for m_eff = 1/2 (omega_0^2 = 2 k_n):
gamma_n = 2 omega_0 L / sqrt(pi^2 + L^2), L = -ln e_n; k_t = 2/7 k_n, gamma_t = 0;
dt = t_c / 40 with t_c = pi / sqrt(omega_0^2 - gamma_n^2 / 4).

Each packing: bulk phi, z with and without rattlers (k_min 4 frictionless, 2
frictional) over the pile and in the bulk (z_bulk: the non-rattlers of the bulk slab,
2 d from the floor and from the top, counting their contacts with non-rattlers and
the floor; the pile's mean includes the free surface's grains), P(z), g(r),
P(f / <f>) (the bulk's grain-grain contacts, each force over the mean of its 2 d slab
of contact heights: the force grows with depth), the mobilisation zeta = |F_t| / (mu
F_n) and the plastic fraction (`analysis.packing`). The packings at k_n = 2e5, e_n =
0.88 are also settled on to a tenth of the threshold: what the criterion leaves of z.
The trends the talk reports, checked in the markdown: the bulk z of frictionless grains
falls toward 6 as they harden; bulk z above 4 for mu = 0.5, nearer 4 for mu = 10; P(f)
of frictionless grains peaked away from 0, below f/<f> = 1 (the talk: at ~0.5); zeta <= 1
in every static packing (to 1e-6: the analysis re-evaluates the damping with the full-step
velocities, the cap saw the step's own), the plastic contacts (zeta > 1 - 1e-6) a
fraction.

Packings are cached (experiments/results/cache/silbert2002_*.json): an interrupted run
resumes. Writes experiments/results/silbert2002.{json,md} and silbert2002_*.png.

Run: python experiments/silbert2002.py [--n 500] [--results DIR]   (the time of each
packing is in the table; the stiffest grains, k_n = 2e6, take most of it)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)  # the weight's overlap is a few float32 steps at k_n = 2e5

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import (CACHE, hooke_damping, machine_info, machine_lines, results_path, table,  # noqa: E402
                     write_json, write_text)

from jaxdem import analysis as A  # noqa: E402
from jaxdem.scenes import container as P  # noqa: E402
from jaxdem.scenes.packing import settle  # noqa: E402

SETS = [(0.5, 0.88), (0.5, 0.5), (0.5, 0.26), (10.0, 0.26), (0.0, 0.88)]
HARDNESS = [2e3, 2e4, 2e5, 2e6]
LX = 7.0
MAX_TIME = 150.0  # tau: the settling bound
TIGHT_TIME = 60.0  # tau: the bound on settling on to a tenth of the threshold


def describe(pack, mu):
    """`container.measure`'s numbers and the bulk's: z_bulk, P(f / <f>) per slab, g(r), zeta."""
    n = pack.config.n
    m = P.measure(pack)
    net = A.contact_network(pack.scene, pack.params, pack.state)
    f_n = np.concatenate([net["pair_fn"], net["wall_fn"]])
    x = np.asarray(pack.state.position)
    bulk = (x[:, 2] > 2.0) & (x[:, 2] < m["z_top"] - 2.0)
    height = x[net["pairs"], 2].mean(axis=1)
    inside = (height > 2.0) & (height < m["z_top"] - 2.0)
    fc, pf = A.force_distribution(net["pair_fn"][inside], bins=20, height=height[inside], slab=2.0)
    r, g = A.radial_distribution(x, pack.scene.box, pack.scene.periodic, r_max=3.5, dr=0.025, reference=bulk,
                                 density=n / (LX * LX * m["z_top"]))
    co = A.coordination(net, np.asarray(pack.state.frozen), k_min=m["k_min"])
    kept = ~co["rattler"]
    both = kept[net["pairs"][:, 0]] & kept[net["pairs"][:, 1]]
    z_kept = (np.bincount(net["pairs"][both].ravel(), minlength=n)
              + np.bincount(net["walls"][kept[net["walls"][:, 0]], 0], minlength=n))
    in_bulk = bulk & kept
    out = dict(m, z_bulk=float(z_kept[in_bulk].mean()) if in_bulk.any() else float("nan"),
               pf=dict(f=fc.tolist(), p=pf.tolist()), gr=dict(r=r.tolist(), g=g.tolist()),
               f_peak=float(fc[np.argmax(pf)]))
    if mu > 0:
        zeta, _ = A.mobilisation(np.concatenate([net["pair_ft"], net["wall_ft"]]), f_n, mu)
        out["zeta_max"] = float(np.max(zeta[np.isfinite(zeta)]))
        out["zeta_hist"] = np.histogram(np.clip(zeta, 0, 1.2), bins=24, range=(0, 1.2))[0].tolist()
    return out


def one(n, mu, e_n, k_n, cache, tighten=False):
    """A packing (cached); with `tighten`, also settled on to a tenth of its threshold
    (at most TIGHT_TIME more): what the criterion leaves of z."""
    path = os.path.join(cache, f"silbert2002_v5_n{n}_mu{mu:g}_e{e_n:g}_k{k_n:g}{'_tight' if tighten else ''}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    gamma_n, t_c = hooke_damping(k_n, e_n)
    dt = t_c / 40.0
    t0 = time.time()
    pack = P.build(P.PackConfig("box", n=n, lx=LX, ly=LX), k_n=k_n, gamma_n=gamma_n, mu=mu, dt=dt,
                   friction=mu > 0, max_steps=int(round(MAX_TIME / dt)), dtype=jax.numpy.float64)
    out = dict(describe(pack, mu), mu=mu, e_n=e_n, k_n=k_n, gamma_n=gamma_n, dt=dt, wall_s=time.time() - t0)
    if tighten and pack.settled:
        ke = 0.1 * pack.threshold
        state, steps, energy = settle(pack.scene, pack.params, pack.state, int(round(TIGHT_TIME / dt)), ke=ke)
        tight = describe(dataclasses.replace(pack, state=state, steps=pack.steps + steps, settled=energy < ke,
                                             reason="tightened", threshold=ke), mu)
        out["tightened"] = {k: tight[k] for k in ("settled", "settle_threshold", "ke_per_grain", "time_tau", "phi",
                                                  "z_mean_no_rattlers", "z_bulk", "rattler_fraction")}
    write_json(path, out)
    with open(path) as f:
        return json.load(f)


def _pz_mean(r):
    pz = np.asarray(r["pz"], float)
    return float(np.arange(len(pz)) @ pz / pz.sum())


def _secondary_peaks(r):
    """g(r)'s maxima in 1.6-1.8 d and 1.9-2.1 d (the sqrt(3) d and 2 d peaks)."""
    x, g = np.asarray(r["gr"]["r"]), np.asarray(r["gr"]["g"])
    return tuple(float(g[(x > lo) & (x < hi)].max()) for lo, hi in ((1.6, 1.8), (1.9, 2.1)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=500, help="grains per packing")
    ap.add_argument("--results", default=None, help="folder for the results (default experiments/results)")
    args = ap.parse_args()
    machine = machine_info()
    cache = os.path.join(args.results, "cache") if args.results else CACHE
    os.makedirs(cache, exist_ok=True)
    cases = [(mu, e, 2e5) for mu, e in SETS] + [(mu, 0.88, k) for mu in (0.5, 0.0) for k in HARDNESS if k != 2e5]
    runs = []
    for mu, e, k in cases:
        runs.append(one(args.n, mu, e, k, cache, tighten=k == 2e5 and e == 0.88))
        r = runs[-1]
        print(f"mu {mu:g}, e_n {e:g}, k_n {k:g}: bulk z {r['z_bulk']:.3f}, phi {r['phi']:.4f}, "
              f"settled {r['settled']}, {r['wall_s']:.0f} s", flush=True)
    write_json(results_path("silbert2002.json", args.results), dict(machine=machine, n=args.n, lx=LX, runs=runs))

    def row(r):
        return [f"{r['mu']:g}", f"{r['e_n']:g}", f"{r['k_n']:g}", f"{r['dt']:.3g}", f"{r['phi']:.4f}",
                f"{r['z_mean']:.3f}", f"{r['z_mean_no_rattlers']:.3f}", f"{r['z_bulk']:.3f}",
                f"{r['rattler_fraction']:.3f}",
                "n/a" if r["mu"] == 0 else f"{r['plastic_fraction']:.3f}",
                "n/a" if r["mu"] == 0 else f"{r['zeta_max']:.6f}", f"{r['f_peak']:.2f}",
                f"{r['settle_threshold']:.2g}", f"{r['ke_per_grain']['translational'] / r['settle_threshold']:.2f}",
                "yes" if r["settled"] else "NO", f"{r['time_tau']:.3g}", f"{r['wall_s']:.0f}"]

    header = ["mu", "e_n", "k_n", "dt", "phi", "z", "z no rattlers", "bulk z", "rattlers", "plastic", "max zeta",
              "P(f) peak f/<f>", "threshold (mg d)", "KE / threshold", "settled", "tau", "wall s"]
    by = {(r["mu"], r["e_n"], r["k_n"]): r for r in runs}
    frictionless = [by[(0.0, 0.88, k)] for k in HARDNESS]
    frictional = [by[(0.5, 0.88, k)] for k in HARDNESS]
    checks = [
        ("frictionless bulk z falls toward 6 as k_n grows (within 0.3 of 6 at 2e6)",
         all(a["z_bulk"] >= b["z_bulk"] - 0.05 for a, b in zip(frictionless, frictionless[1:]))
         and abs(frictionless[-1]["z_bulk"] - 6) < 0.3,
         ", ".join(f"{r['z_bulk']:.3f}" for r in frictionless)),
        ("bulk z above 4 for mu = 0.5 at every k_n (settled packings)",
         all(r["z_bulk"] > 4 for r in frictional if r["settled"]),
         ", ".join(f"{r['z_bulk']:.3f}{'' if r['settled'] else ' (not settled)'}" for r in frictional)),
        ("bulk z at mu = 10 below mu = 0.5 (e_n = 0.26)",
         by[(10.0, 0.26, 2e5)]["z_bulk"] < by[(0.5, 0.26, 2e5)]["z_bulk"],
         f"{by[(10.0, 0.26, 2e5)]['z_bulk']:.3f} vs {by[(0.5, 0.26, 2e5)]['z_bulk']:.3f}"),
        ("P(z) shifts down with mu: its mean falls from frictionless to mu = 0.5 (e_n = 0.88) and from mu = 0.5 "
         "to 10 (e_n = 0.26)",
         _pz_mean(by[(0.0, 0.88, 2e5)]) > _pz_mean(by[(0.5, 0.88, 2e5)])
         and _pz_mean(by[(0.5, 0.26, 2e5)]) > _pz_mean(by[(10.0, 0.26, 2e5)]),
         f"{_pz_mean(by[(0.0, 0.88, 2e5)]):.3f} > {_pz_mean(by[(0.5, 0.88, 2e5)]):.3f}; "
         f"{_pz_mean(by[(0.5, 0.26, 2e5)]):.3f} > {_pz_mean(by[(10.0, 0.26, 2e5)]):.3f}"),
        ("the secondary peaks of g(r) (its maxima in 1.6-1.8 d and 1.9-2.1 d: sqrt(3) d and 2 d) weaken with mu: "
         "lower at mu = 0.5 than frictionless (e_n = 0.88), and at mu = 10 than 0.5 (e_n = 0.26)",
         all(a > b for pair in (((0.0, 0.88), (0.5, 0.88)), ((0.5, 0.26), (10.0, 0.26)))
             for a, b in zip(*(_secondary_peaks(by[(*k, 2e5)]) for k in pair))),
         "; ".join(" vs ".join("/".join(f"{p:.3f}" for p in _secondary_peaks(by[(*k, 2e5)])) for k in pair)
                   for pair in (((0.0, 0.88), (0.5, 0.88)), ((0.5, 0.26), (10.0, 0.26))))),
        ("frictionless P(f/<f>) (bulk, per 2 d slab, bins of 0.25) peaks away from 0 and below 1: "
         "0.25 < f/<f> < 1 (the talk: ~0.5)",
         all(0.25 < r["f_peak"] < 1.0 for r in frictionless),
         ", ".join(f"{r['f_peak']:.3f}" for r in frictionless)),
        ("no zeta above 1 + 1e-6 in any frictional packing (the Coulomb cap; the forces are re-evaluated with the "
         "full-step velocities, the cap saw the step's own)",
         all(r["zeta_max"] <= 1 + 1e-6 for r in runs if r["mu"] > 0),
         f"max {max(r['zeta_max'] for r in runs if r['mu'] > 0):.9f}"),
        ("every packing settled", all(r["settled"] for r in runs), f"{sum(r['settled'] for r in runs)}/{len(runs)}"),
    ]
    lines = ["# Packings against friction, restitution and hardness (Silbert et al. 2002)", "",
             f"N = {args.n} unit grains filled all at once into a periodic {LX:g} x {LX:g} d box over a floor, "
             "in float64, and settled (translational KE per grain below 0.4 x "
             "the elastic energy of a contact carrying one grain's weight, (m g)^2 / (2 k_n); at most 150 tau); "
             "Hooke, gamma_n from e_n (closed form), k_t = 2/7 k_n, dt = t_c/40. phi: bulk slab 2 d from the floor "
             "and the top. P(f/<f>): the bulk's grain-grain contacts, each over the mean force of its 2 d slab of "
             "contact heights. `python experiments/silbert2002.py` regenerates this file.", "",
             *machine_lines(machine), ""]
    lines += table(header, [row(r) for r in runs])
    tight = [r for r in runs if "tightened" in r]
    lines += ["", f"What the criterion leaves of z: the packings at k_n = 2e5, e_n = 0.88 settled on to a tenth of "
              f"their threshold (at most {TIGHT_TIME:g} tau more):", ""]
    lines += table(["mu", "threshold / 10 (mg d)", "reached", "tau", "phi", "z no rattlers", "bulk z", "rattlers",
                    "change of bulk z"],
                   [[f"{r['mu']:g}", f"{t['settle_threshold']:.2g}", "yes" if t["settled"] else "no",
                     f"{t['time_tau']:.3g}", f"{t['phi']:.4f}", f"{t['z_mean_no_rattlers']:.3f}", f"{t['z_bulk']:.3f}",
                     f"{t['rattler_fraction']:.3f}", f"{t['z_bulk'] - r['z_bulk']:+.3f}"]
                    for r in tight for t in [r["tightened"]]])
    lines += ["", "The talk's trends, checked on these packings:", ""]
    lines += table(["trend", "holds", "numbers"], [[c, "yes" if ok else "NO", s] for c, ok, s in checks])
    print(write_text(results_path("silbert2002.md", args.results), "\n".join(lines) + "\n"))

    from jaxdem.app.plot import pyplot
    plt = pyplot()
    fig, ax = plt.subplots(1, 3, figsize=(13, 4))
    for r in runs[:len(SETS)]:
        label = "frictionless" if r["mu"] == 0 else f"mu {r['mu']:g}, e_n {r['e_n']:g}"
        pz = np.asarray(r["pz"], float)
        ax[0].plot(np.arange(len(pz)), pz / pz.sum(), ".-", label=label)
        ax[1].plot(r["gr"]["r"], r["gr"]["g"], "-", lw=0.8, label=label)
        ax[2].plot(r["pf"]["f"], r["pf"]["p"], ".-", label=label)
    ax[0].set(xlabel="z", ylabel="P(z)")
    ax[1].set(xlabel="r (d)", ylabel="g(r) (bulk grains)", xlim=(0.8, 3.5))
    ax[2].set(xlabel="f / <f> (mean of its 2 d slab)", ylabel="P(f / <f>) (bulk contacts)")
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(results_path("silbert2002_sets.png", args.results), dpi=120)
    fig, ax = plt.subplots(figsize=(5, 4))
    ax.semilogx(HARDNESS, [r["z_bulk"] for r in frictionless], "ko-", label="frictionless")
    ax.semilogx(HARDNESS, [r["z_bulk"] for r in frictional], "bs-", label="mu = 0.5")
    ax.axhline(6, color="k", ls=":")
    ax.axhline(4, color="b", ls=":")
    ax.set(xlabel="k_n (mg/d)", ylabel="bulk z without rattlers")
    ax.legend()
    fig.tight_layout()
    fig.savefig(results_path("silbert2002_hardness.png", args.results), dpi=120)


if __name__ == "__main__":
    main()
