"""Where the pile-to-pile spread of steady V comes from: the rough base, the fill, or the
finite averaging window.

Piles of the flow-rule fit's chute (flow_rule_fit.CONFIG: box, grain, settling) on a
crossed design of base seeds x fill seeds (`ChuteConfig.base_seed`, `seed`), all at one
(theta, h, mu), run as one ensemble: `develop` steps (the targets' 200 tau), then
`windows` consecutive windows of `average_steps` (the fit's averaging window). Per pile
the window means of the mean x velocity; from them

- the window noise s_w: the pooled spread (ddof 1) of a pile's window means, i.e. the
  error of one window's V (what one evaluation of the fit measures);
- per pile its V (mean of its windows, error s_w / sqrt(windows));
- the two-way analysis of the piles' V: base means, fill means, and the spread of each
  against what the window noise alone gives (a base effect is real when the base means
  differ by more than the noise of their means).

    python experiments/pile_variance.py [--bases 10 11 0 --fills 10 0] [--theta 26 --height 10 --mu 0.7]
        [--box 20 10] [--windows 3] [--name pile_variance]
    python experiments/pile_variance.py --angles NAME [NAME ...] [--name pile_variance_angles]

`--angles` reads runs of this script (results NAME.json) with the same bases at other
angles and tabulates each base's offset from its angle's mean of bases (fills averaged):
whether a base that is fast at one angle is fast at the others (its offset shared by
the rows of a fit), with the correlation of the offsets between each pair of angles.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time

import numpy as np

import harness as H
from flow_rule_fit import CONFIG


def build_piles(bases, fills, theta, height, mu, lx, ly):
    """One settled pile per (base seed, fill seed), base-major, tilted to theta."""
    from jaxdem.scenes import chute as CH
    c = CONFIG
    piles = []
    for b in bases:
        for f in fills:
            config = CH.ChuteConfig(theta=theta, height=height, lx=lx, ly=ly, base=c["base"],
                                    polydispersity=c["polydispersity"], seed=f, base_seed=b)
            piles.append(CH.build(config, **c["material"], mu=mu, settle_steps=c["settle_steps"]))
            print(f"pile base {b} fill {f}: settled in {piles[-1].settle_steps} steps", flush=True)
    return piles


def analyse(window_means, bases, fills):
    """The decomposition of (n_piles, windows) window means, piles base-major."""
    m = np.asarray(window_means, float)
    n_b, n_f, w = len(bases), len(fills), m.shape[1]
    s_w = float(np.sqrt(np.mean(np.var(m, axis=1, ddof=1))))  # pooled over piles, dof n (w - 1)
    v = m.mean(axis=1).reshape(n_b, n_f)
    noise_v = s_w / np.sqrt(w)  # error of one pile's V from the windows alone
    out = dict(window_noise=s_w, window_noise_dof=int(m.shape[0] * (w - 1)), pile_v=v.tolist(),
               pile_v_error=noise_v, pile_spread=float(np.std(v, ddof=1)),
               pile_spread_from_noise=noise_v)
    if n_b > 1:
        base_means = v.mean(axis=1)
        out.update(base_means=base_means.tolist(), base_spread=float(np.std(base_means, ddof=1)),
                   base_spread_from_noise=float(noise_v / np.sqrt(n_f)))
    if n_f > 1:
        fill_means = v.mean(axis=0)
        out.update(fill_means=fill_means.tolist(), fill_spread=float(np.std(fill_means, ddof=1)),
                   fill_spread_from_noise=float(noise_v / np.sqrt(n_b)))
    if n_b > 1 and n_f > 1:
        resid = v - v.mean(axis=1, keepdims=True) - v.mean(axis=0, keepdims=True) + v.mean()
        dof = (n_b - 1) * (n_f - 1)
        out.update(interaction_rms=float(np.sqrt(np.sum(resid ** 2) / dof)), interaction_dof=dof)
    return out


def markdown(r, machine, command):
    a = r["analysis"]
    L = [f"# Pile-to-pile spread of steady V: base, fill, window (theta = {r['theta']:g} deg, h = {r['height']:g} d, "
         f"mu = {r['mu']:g})", "", f"Produced by `{command}`.", "",
         f"Chute: {r['lx']:g} x {r['ly']:g} d, flow_rule_fit's grain and settling; {r['develop_steps']} steps "
         f"({r['develop_tau']:g} tau) of flow, then {r['windows']} windows of {r['average_steps']} steps "
         f"({r['window_tau']:g} tau, the fit's averaging window). {r['particle_steps']:.3g} particle-steps, "
         f"{r['wall_s']:.0f} s.", ""]
    rows = []
    for i, b in enumerate(r["bases"]):
        for j, f in enumerate(r["fills"]):
            k = i * len(r["fills"]) + j
            rows.append([str(b), str(f), " ".join(f"{x:.3f}" for x in r["window_means"][k]),
                         f"{a['pile_v'][i][j]:.3f} +- {a['pile_v_error']:.3f}", r["regimes"][k]])
    L += H.table(["base seed", "fill seed", "window means (d/tau)", "V (d/tau)", "regime (whole run)"], rows)
    L += ["", f"- one window's noise s_w = {a['window_noise']:.3f} d/tau (pooled, {a['window_noise_dof']} dof)",
          f"- spread of the piles' V: {a['pile_spread']:.3f} d/tau; window noise alone: "
          f"{a['pile_spread_from_noise']:.3f}"]
    if "base_spread" in a:
        L.append(f"- base means {' '.join(f'{x:.3f}' for x in a['base_means'])}: spread {a['base_spread']:.3f} "
                 f"d/tau; noise alone {a['base_spread_from_noise']:.3f}")
    if "fill_spread" in a:
        L.append(f"- fill means {' '.join(f'{x:.3f}' for x in a['fill_means'])}: spread {a['fill_spread']:.3f} "
                 f"d/tau; noise alone {a['fill_spread_from_noise']:.3f}")
    if "interaction_rms" in a:
        L.append(f"- base x fill residual rms {a['interaction_rms']:.3f} d/tau ({a['interaction_dof']} dof); "
                 f"noise alone {a['pile_v_error']:.3f}")
    L += ["", *H.machine_lines(machine), ""]
    return "\n".join(L)


def angles(names, name):
    """The `--angles` table of runs `names` (module text)."""
    runs = []
    for n in names:
        path = H.results_path(n + ".json")
        if not os.path.exists(path):
            raise SystemExit(f"--angles: no results {path} (a run of this script's --name {n})")
        with open(path) as f:
            runs.append(json.load(f)["result"])
    bases = runs[0]["bases"]
    if any(r["bases"] != bases for r in runs):
        raise SystemExit(f"--angles: the runs' bases differ ({[r['bases'] for r in runs]}): "
                         "give runs of the same bases")
    runs.sort(key=lambda r: r["theta"])
    means = np.asarray([np.mean(r["analysis"]["pile_v"], axis=1) for r in runs])  # (angles, bases)
    offset = means - means.mean(axis=1, keepdims=True)
    rows = [[str(b)] + [f"{means[a, i]:.3f} ({offset[a, i]:+.3f}, {100 * offset[a, i] / means[a].mean():+.1f}%)"
                        for a in range(len(runs))] for i, b in enumerate(bases)]
    noise = [r["analysis"]["pile_v_error"] / np.sqrt(len(r["fills"])) for r in runs]  # of a base's mean
    L = ["# A base's offset at each angle (experiments/pile_variance.py --angles)", "",
         f"Produced by `python experiments/pile_variance.py --angles {' '.join(names)}"
         + (f" --name {name}`" if name != "pile_variance_angles" else "`") + f" from {', '.join(names)}.", "",
         "Per base: its V (mean of its piles, d/tau) and its offset from the angle's mean over the bases.", ""]
    L += H.table(["base seed"] + [f"{r['theta']:g} deg" for r in runs], rows)
    L += ["", "- noise of a base's mean from the windows alone: "
          + ", ".join(f"{x:.3f} at {r['theta']:g} deg" for x, r in zip(noise, runs))]
    for a in range(len(runs)):
        for b in range(a + 1, len(runs)):
            c = float(np.corrcoef(offset[a], offset[b])[0, 1])
            L.append(f"- correlation of the offsets, {runs[a]['theta']:g} and {runs[b]['theta']:g} deg: {c:+.2f} "
                     f"({len(bases)} bases)")
    L.append("")
    print(H.write_text(H.results_path(name + ".md"), "\n".join(L)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bases", type=int, nargs="+", default=[10, 11, 0])
    ap.add_argument("--fills", type=int, nargs="+", default=[10, 0])
    ap.add_argument("--theta", type=float, default=26.0)
    ap.add_argument("--height", type=float, default=10.0)
    ap.add_argument("--mu", type=float, default=0.7)
    ap.add_argument("--box", type=float, nargs=2, default=[20.0, 10.0], metavar=("LX", "LY"))
    ap.add_argument("--windows", type=int, default=3)
    ap.add_argument("--name", default=None, help="results stem (default pile_variance, with --angles "
                                                  "pile_variance_angles)")
    ap.add_argument("--angles", nargs="+", metavar="NAME", help="tabulate earlier runs' bases over their angles")
    args = ap.parse_args()
    if args.angles:
        return angles(args.angles, args.name or "pile_variance_angles")
    args.name = args.name or "pile_variance"
    if args.windows < 2:
        raise SystemExit(f"--windows must be >= 2 (the window noise needs two), got {args.windows}")
    if min(args.bases + args.fills) < 0:
        raise SystemExit("--bases, --fills: seeds must be >= 0")
    command = "python experiments/pile_variance.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    from jaxdem.app.chute_run import run_chute
    from jaxdem.backend import use_cpu_devices
    n_piles = len(args.bases) * len(args.fills)
    use_cpu_devices(min(os.cpu_count() or 1, n_piles))  # as flow_rule_fit: members sharded over the cores
    c = CONFIG
    machine = H.machine_info()
    t0 = time.perf_counter()
    piles = build_piles(args.bases, args.fills, args.theta, args.height, args.mu, *args.box)
    develop, average, every = c["target_develop_steps"], c["average_steps"], c["sample_every"]
    n_steps = develop + args.windows * average
    res = run_chute(piles[0], n_steps, sample_every=every, seeds=piles[1:], average_last=average / n_steps)
    series = np.asarray(res["series"]["mean_vx"]).reshape(n_steps // every, len(piles))
    per = average // every
    tail = series[develop // every:]
    window_means = [[float(tail[w * per:(w + 1) * per, k].mean()) for w in range(args.windows)]
                    for k in range(len(piles))]
    dt = float(c["material"]["dt"])
    r = dict(bases=args.bases, fills=args.fills, theta=args.theta, height=args.height, mu=args.mu,
             lx=args.box[0], ly=args.box[1], develop_steps=develop, develop_tau=develop * dt, average_steps=average,
             window_tau=average * dt, windows=args.windows, sample_every=every, window_means=window_means,
             regimes=[str(x) for x in res["regime"]], series=series.T.tolist(),
             particle_steps=int(res["n_mobile"]) * n_steps * len(piles), wall_s=time.perf_counter() - t0,
             analysis=analyse(window_means, args.bases, args.fills), git=H.git_revision())
    H.write_json(H.results_path(args.name + ".json"), dict(config=CONFIG, machine=machine, command=command, result=r))
    print(H.write_text(H.results_path(args.name + ".md"), markdown(r, machine, command)))


if __name__ == "__main__":
    main()
