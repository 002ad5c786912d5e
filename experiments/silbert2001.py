"""Silbert et al. (2001) chute flow: velocity profiles at h = 20 and their Bagnold fits, <v>
against h^(3/2) at fixed theta, and the regime map theta_r(h) (the angle below which flow
stops).

Two parts, each its own results file (run them one after the other or side by side):
  profiles: one settled pile of height h = 20, all its tilt angles as one ensemble (one
            compiled call), long enough to reach steady flow; profiles averaged at the end.
            It runs through a resumable sweep run file (results/cache/, as `jaxdem sweep`
            writes): an interrupted run continues from its last chunk when started again.
  map:      theta_r(h) as Silbert, Landry & Grest (2003) define it: the angle at which a
            *flowing* pile comes to rest (a pile at rest tilted until it flows measures
            the larger maximum angle of stability theta_m instead). For each height a
            settled pile flows at `flow_theta` for `flow_steps`, then that flowing state
            is tilted back to a few angles (one ensemble per height); then single angles
            (up to `extend` of them) from the same flowing state until a stopped angle and
            the next flowing one are 1 degree apart (`next_angle`).
Writes experiments/results/silbert2001_{profiles,map}.json, then silbert2001.md and PNG
figures from whichever parts exist.

    python experiments/silbert2001.py                   # quick sizes (time stated in the .md)
    python experiments/silbert2001.py --part map        # one part only
    python experiments/silbert2001.py --refine          # continue a finished map's brackets
    python experiments/silbert2001.py --report          # only rebuild the table and figures
    python experiments/silbert2001.py --full            # Silbert's 20 x 10 box, longer runs
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

from jaxdem import analysis as M
from jaxdem import io
from jaxdem.app import chute_run as CR
from jaxdem.scenes import chute as CH

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import RESULTS, table, write_json, write_text  # noqa: E402

TAU_STEPS = 10_000  # steps per tau at dt = 1e-4

QUICK = dict(
    profiles=dict(lx=10.0, ly=5.0, height=20.0, thetas=(22.0, 24.0), steps=3_000_000, average_last=1 / 3,
                  run_file="cache/silbert2001_profiles.h5"),
    map=dict(lx=5.25, ly=5.25, heights=(8.0, 12.0, 16.0),
             thetas=((20.0, 21.0, 22.0, 23.0, 24.0), (19.0, 20.0, 21.0, 22.0, 24.0), (19.0, 20.0, 21.0, 22.0, 24.0)),
             flow_theta=24.0, flow_steps=300_000, steps=400_000, extend=2),
    theta_fixed=24.0, settle=100_000)
FULL = dict(
    profiles=dict(lx=20.0, ly=10.0, height=20.0, thetas=(20.0, 21.0, 22.0, 23.0, 24.0, 25.0, 26.0),
                  steps=3_000_000, average_last=1 / 3, run_file="cache/silbert2001_full_profiles.h5"),
    map=dict(lx=20.0, ly=10.0, heights=(10.0, 15.0, 20.0, 30.0),
             thetas=((20.0, 21.0, 22.0, 23.0, 24.0), (19.0, 20.0, 21.0, 22.0, 24.0), (18.0, 19.0, 20.0, 21.0, 24.0),
                     (18.0, 19.0, 20.0, 21.0, 24.0)), flow_theta=24.0, flow_steps=500_000, steps=1_000_000, extend=3),
    theta_fixed=24.0, settle=200_000)


def machine():
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.system()}"


def members(res, thetas, sample_every):
    """Per-member records of an ensemble result (numpy -> lists), with the <v_x> series
    coarsened to one value per tau."""
    vx = np.asarray(res["series"]["mean_vx"])  # (samples, members)
    out = []
    for b, th in enumerate(thetas):
        out.append(dict(theta=th, regime=res["regime"][b], mean_vx=res["mean_vx"][b], h=res["h"][b],
                        phi_bulk=res["phi_bulk"][b], stress_ratio=res["stress_ratio"][b],
                        bagnold_A=res["bagnold_A"][b], bagnold_r2=res["bagnold_r2"][b],
                        vx=res["profiles"]["vx"][b].tolist(), phi=res["profiles"]["phi"][b].tolist(),
                        vx_per_tau=per_tau(vx[:, b], sample_every).tolist()))
    return out


def per_tau(series, sample_every):
    """A series sampled every `sample_every` steps as one mean per tau."""
    return M.window_means(series, max(1, TAU_STEPS // sample_every))


def pile(c, h, theta, settle):
    """A settled pile of height h in the part's box (c: the part's config)."""
    return CH.build(CH.ChuteConfig(theta=theta, height=h, lx=c["lx"], ly=c["ly"]), settle_steps=settle)


def flowing_pile(c, h, settle, sample_every):
    """A settled pile of height h that has flowed at c["flow_theta"] for c["flow_steps"]
    (the start of every map angle), and the <v_x> per tau of that flow."""
    chute = pile(c, h, c["flow_theta"], settle)
    res = CR.run_chute(chute, c["flow_steps"], sample_every=sample_every, progress=True)
    return dataclasses.replace(chute, state=res["state"]), per_tau(res["series"]["mean_vx"], sample_every)


def run_ensemble(chute, thetas, steps, sample_every, average_last=0.5):
    t0 = time.perf_counter()
    res = CR.run_chute(chute, steps, sample_every=sample_every, thetas=list(thetas), average_last=average_last,
                       progress=True)
    return res, time.perf_counter() - t0


def run_profiles(cfg, settle, sample_every):
    """The h = 20 ensemble through its run file: continued when the file holds an
    unfinished run, started otherwise (a finished file is refused: delete it to rerun)."""
    c = cfg["profiles"]
    path = os.path.join(RESULTS, c["run_file"])
    t0 = time.perf_counter()
    if os.path.exists(path):
        run_file = io.read_run(path)
        if "final" in run_file:
            raise SystemExit(f"{path} holds a finished run (its results are in the .json); delete it to rerun")
        sample_every = int(run_file["meta"]["sample_every"])
        print(f"continuing {path} from step {len(run_file['series']['time']) * sample_every}", flush=True)
        res, resumed = CR.resume_chute(path, progress=True), True
    else:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        chute = pile(c, c["height"], c["thetas"][0], settle)
        meta = CR.run_meta(chute, c["steps"], sample_every=sample_every, thetas=c["thetas"],
                           average_last=c["average_last"])
        with io.RunFile(path, chute.scene, chute.params, meta=meta) as writer:
            res = CR.run_chute(chute, c["steps"], sample_every=sample_every, thetas=list(c["thetas"]),
                               average_last=c["average_last"], writer=writer, progress=True)
            writer.write_final(res["profiles"], CR.summary_of(res))
        resumed = False
    return dict(config=c, n_grains=res["n_mobile"], z=res["profiles"]["z"].tolist(),
                members=members(res, c["thetas"], sample_every), particle_steps_per_s=res["particle_steps_per_s"],
                wall_s=time.perf_counter() - t0, resumed=resumed, machine=machine())


def bracket(ms):
    """(steepest stopped angle, next steeper angle run), each None when absent."""
    stopped = [m["theta"] for m in ms if m["regime"] == "no_flow"]
    if not stopped:
        return None, None
    above = [m["theta"] for m in ms if m["theta"] > max(stopped)]
    return max(stopped), (min(above) if above else None)


def theta_r(ms):
    """Angle below which flow stops: midpoint between the steepest stopped angle and the
    next steeper (flowing) one; None without such a pair."""
    top, above = bracket(ms)
    return None if top is None or above is None else 0.5 * (top + above)


def next_angle(ms):
    """The next angle to run for a height, or None: below the lowest angle when nothing
    stopped, above the steepest stopped one when nothing above it flows, else the
    midpoint (1 degree grid) of a bracket wider than 1 degree."""
    top, above = bracket(ms)
    if top is None:
        return min(m["theta"] for m in ms) - 1.0
    if above is None:
        return top + 1.0
    return float(np.floor(top + (above - top) / 2)) if above - top > 1.0 else None


def refine(chute, ms, c, sample_every):
    """Runs single angles chosen by `next_angle` (at most c["extend"] of them)."""
    for _ in range(c["extend"]):
        nxt = next_angle(ms)
        if nxt is None:
            break
        res, _ = run_ensemble(chute, [nxt], c["steps"], sample_every)
        ms = sorted(ms + members(res, [nxt], sample_every), key=lambda m: m["theta"])
    return ms


def report_height(h, entry):
    print(f"h = {h:g}: " + ", ".join(f"{m['theta']:g}: {m['regime']} {m['mean_vx']:.3f}" for m in entry["members"])
          + f"; theta_r = {entry['theta_r']}", flush=True)


def run_map(cfg, settle, sample_every):
    c = cfg["map"]
    heights, t_start = {}, time.perf_counter()
    for h, thetas in zip(c["heights"], c["thetas"], strict=True):
        chute, flow_vx = flowing_pile(c, h, settle, sample_every)
        res, _ = run_ensemble(chute, thetas, c["steps"], sample_every)
        ms = refine(chute, members(res, thetas, sample_every), c, sample_every)
        heights[h] = dict(n_grains=res["n_mobile"], z=res["profiles"]["z"].tolist(), members=ms, theta_r=theta_r(ms),
                          flow_vx_per_tau=flow_vx.tolist())
        report_height(h, heights[h])
    return dict(config=c, heights=heights, wall_s=time.perf_counter() - t_start, machine=machine())


def reclassify(ms):
    """Regimes of stored members by the current `analysis.flow_regime` (windows of a fifth
    of the run, as `run_chute`), from their per-tau <v_x> series."""
    for m in ms:
        v = m["vx_per_tau"]
        m["regime"] = M.flow_regime(v, max(1, len(v) // 5))
    return ms


def refine_map(path, cfg, settle, sample_every):
    """Continues a finished map (its .json): stored members reclassified, then `refine`
    for every height, same piles."""
    with open(path) as f:
        out = json.load(f)
    c, t_start = out["config"], time.perf_counter()
    if "flow_theta" not in c:
        raise SystemExit(f"{path} holds a map started from rest (theta_m, not theta_r): rerun --part map")
    for h, entry in out["heights"].items():
        ms = reclassify(entry["members"])
        if next_angle(ms) is not None:
            ms = refine(flowing_pile(c, float(h), settle, sample_every)[0], ms, c, sample_every)
        entry.update(members=ms, theta_r=theta_r(ms))
        report_height(float(h), entry)
    out["wall_s"] += time.perf_counter() - t_start
    return out


def fmt(v, p=3):
    return "-" if v is None or not np.isfinite(v) else f"{v:.{p}f}"


def member_table(rows):
    """Markdown table of (h, member) pairs."""
    return table(["h", "theta", "regime", "<v_x> (d/tau, last window)", "h measured", "phi bulk",
                  "-sigma_xz/sigma_zz", "tan theta", "Bagnold A", "R^2"],
                 [[f"{h:g}", f"{m['theta']:g}", m["regime"], fmt(m["mean_vx"]), fmt(m["h"], 1), fmt(m["phi_bulk"]),
                   fmt(m["stress_ratio"]), f"{np.tan(np.deg2rad(m['theta'])):.3f}", fmt(m["bagnold_A"], 4),
                   fmt(m["bagnold_r2"])] for h, m in rows])


def drift_text(vx_per_tau, average_last):
    """'+7.7% +- 3.4% over the last 100 tau' for a per-tau <v_x> series averaged over its last fraction."""
    v = np.asarray(vx_per_tau)
    first = int(np.floor(len(v) * (1.0 - average_last)))
    t = np.arange(1, len(v) + 1, dtype=float)
    drift, error, _, _ = M.relative_drift(t[first:], v[first:], len(v) - first)
    return f"{100 * drift:+.2g}% +- {100 * error:.2g}% over the last {len(v) - first} tau"


def write_table(parts, path, flag):
    lines = ["# Silbert (2001) chute: rough base, reference grain (k_n = 2e5, gamma_n = 50, mu = 0.5), "
             "dt = 1e-4 tau", "",
             f"Made by `python experiments/silbert2001.py{flag}`. Regimes as the runs reported them, from the <v_x> "
             "series in windows of a fifth of the run: no_flow = last window below 1e-3 d/tau or below a tenth of the "
             "largest window (flowed after tilting, then came to rest: creep); steady = the last three window means "
             "within 5% (the criterion of that time; `analysis.steady_flow` now also asks for 10 flow times, a drift "
             "below 10% and the momentum balance); accelerating = rising more than 5% over each of the last two "
             "windows; transient = neither.", ""]
    if "profiles" in parts:
        p = parts["profiles"]
        c = p["config"]
        lines += [f"## Profiles at h = {c['height']:g}", "",
                  f"{c['lx']:g} x {c['ly']:g} d, {p['n_grains']} grains, {c['steps'] // TAU_STEPS} tau per angle, "
                  f"profiles averaged over the last {c['average_last'] * c['steps'] / TAU_STEPS:.0f} tau. "
                  f"{p['machine']}: {p['wall_s'] / 60:.1f} min"
                  f"{' (the last, resumed part)' if p.get('resumed') else ''}, "
                  f"{p['particle_steps_per_s'] / 1e6:.2f} M particle-steps/s.", ""]
        lines += member_table([(c["height"], m) for m in p["members"]])
        lines += ["", "<v_x> per 10 tau: " + "; ".join(
            f"{m['theta']:g} deg: " + " ".join(f"{v:.2f}" for v in M.window_means(m["vx_per_tau"], 10))
            for m in p["members"]), ""]
        lines += ["Drift of <v_x> over the averaging window (`analysis.relative_drift` of the per-tau series, the "
                  "trend criterion of `analysis.steady_flow`: at most 10%; the block stresses of its momentum "
                  "criterion were not stored): " + "; ".join(
                      f"{m['theta']:g} deg {drift_text(m['vx_per_tau'], c['average_last'])}" for m in p["members"]), ""]
    if "map" in parts:
        mp = parts["map"]
        c = mp["config"]
        lines += ["## Regime map", "",
                  f"{c['lx']:g} x {c['ly']:g} d. Each height: a settled pile flows at {c['flow_theta']:g} deg for "
                  f"{c['flow_steps'] // TAU_STEPS} tau; that flowing state is tilted back to each angle and run "
                  f"{c['steps'] // TAU_STEPS} tau (theta_r: the angle at which a flowing pile comes to rest). "
                  f"{mp['machine']}: {mp['wall_s'] / 60:.1f} min.", ""]
        lines += member_table([(float(h), m) for h, r in mp["heights"].items() for m in r["members"]])
        lines += [""] + [f"h = {float(h):g}: <v_x> per tau at the end of the {c['flow_theta']:g} deg flow "
                         + " ".join(f"{v:.2f}" for v in r["flow_vx_per_tau"][-5:]) + "; per 5 tau after the tilt: "
                         + "; ".join(f"{m['theta']:g} deg "
                                     + " ".join(f"{v:.3f}" for v in M.window_means(m["vx_per_tau"], 5))
                                     for m in r["members"]) for h, r in mp["heights"].items()]
        lines += ["", "theta_r(h) (midpoint between the steepest stopped angle and the next flowing one, deg): " +
                  ", ".join(f"h = {float(h):g}: {fmt(r['theta_r'], 1)}" for h, r in mp["heights"].items()), ""]
    return write_text(path, "\n".join(lines))


def save(plt, fig, path):
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot(parts, stem, theta_fixed):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if "profiles" in parts:
        p = parts["profiles"]
        z = np.asarray(p["z"])
        fig, ax = plt.subplots(figsize=(5, 4))
        for m in p["members"]:
            if m["regime"] == "no_flow":
                continue
            inside = np.asarray(m["phi"]) > 0.05  # slabs with grains
            (line,) = ax.plot(np.asarray(m["vx"])[inside], z[inside], ".", label=f"{m['theta']:g} deg ({m['regime']})")
            a, hh = m["bagnold_A"], m["h"]
            if a is not None and np.isfinite(a):
                zz = np.linspace(0, hh, 100)
                ax.plot(a * (hh ** 1.5 - (hh - zz) ** 1.5), zz, "-", color=line.get_color())
        h = p["config"]["height"]
        ax.set(xlabel="v_x (d/tau)", ylabel="z (d)", title=f"h = {h:g}: profiles and Bagnold fits", ylim=(0, h + 3))
        ax.legend(fontsize=7)
        save(plt, fig, stem + "_profiles.png")
        fig, ax = plt.subplots(figsize=(5, 4))
        for m in p["members"]:
            ax.plot(np.arange(len(m["vx_per_tau"])) + 0.5, m["vx_per_tau"], label=f"{m['theta']:g} deg")
        ax.set(xlabel="t (tau)", ylabel="<v_x> (d/tau)", title=f"h = {h:g}: approach to steady flow")
        ax.legend(fontsize=7)
        save(plt, fig, stem + "_vx_series.png")
    if "map" in parts:
        hs = parts["map"]["heights"]
        fig, ax = plt.subplots(figsize=(5, 4))
        style = {"no_flow": ("s", "gray"), "steady": ("o", "tab:blue"), "accelerating": ("^", "tab:red"),
                 "transient": ("d", "tab:orange")}
        for h, r in hs.items():
            for m in r["members"]:
                mk, col = style[m["regime"]]
                ax.plot(m["theta"], float(h), mk, color=col, label=m["regime"])
            if r["theta_r"] is not None:
                ax.plot(r["theta_r"], float(h), "k|", ms=14, label="theta_r")
        handles, labels = ax.get_legend_handles_labels()
        uniq = dict(zip(labels, handles, strict=True))
        ax.legend(uniq.values(), uniq.keys(), fontsize=7)
        ax.set(xlabel="theta (deg)", ylabel="h (d)", title="regime map")
        save(plt, fig, stem + "_regimes.png")
        fig, ax = plt.subplots(figsize=(5, 4))
        for r in hs.values():
            for m in r["members"]:
                if m["theta"] == theta_fixed and m["regime"] != "no_flow":
                    ax.plot(m["h"] ** 1.5, m["mean_vx"], "o", color="tab:blue")
                    ax.annotate(m["regime"], (m["h"] ** 1.5, m["mean_vx"]), fontsize=7)
        ax.set(xlabel="h^(3/2) (d^(3/2), h measured)", ylabel="<v_x> (d/tau)", title=f"theta = {theta_fixed:g} deg")
        save(plt, fig, stem + "_v_vs_h.png")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="Silbert's box and run lengths (many hours on 2 cores)")
    ap.add_argument("--part", choices=("profiles", "map", "all"), default="all")
    ap.add_argument("--sample-every", type=int, default=1000)
    ap.add_argument("--report", action="store_true", help="only rebuild the table and figures from the .json files")
    ap.add_argument("--refine", action="store_true",
                    help="continue the finished map: bisect brackets wider than 1 degree (same piles)")
    ap.add_argument("--results", default=RESULTS,
                    help="folder of the .json, .md and figures (the profiles' run file stays under results/cache)")
    args = ap.parse_args()
    cfg, name = (FULL, "silbert2001_full") if args.full else (QUICK, "silbert2001")
    for part in ("profiles", "map"):
        path = os.path.join(args.results, f"{name}_{part}.json")
        if args.refine and part == "map":
            out = refine_map(path, cfg, cfg["settle"], args.sample_every)
        elif args.report or args.refine or args.part not in (part, "all"):
            continue
        else:
            out = (run_profiles if part == "profiles" else run_map)(cfg, cfg["settle"], args.sample_every)
        write_json(path, out)
    parts = {}
    for part in ("profiles", "map"):
        path = os.path.join(args.results, f"{name}_{part}.json")
        if os.path.exists(path):
            with open(path) as f:
                parts[part] = json.load(f)
    text = write_table(parts, os.path.join(args.results, name + ".md"), " --full" if args.full else "")
    plot(parts, os.path.join(args.results, name), cfg["theta_fixed"])
    print(text)


if __name__ == "__main__":
    main()
