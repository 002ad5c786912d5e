"""Recovery of friction from synthetic flow-rule data by the secant fit of `jaxdem calibrate
flow-rule` (calibrate.chutes, calibrate.secant).

For each held-out mu: the targets are the mean velocities of chutes at that mu built from
other pile seeds (TARGET_SEEDS) than the fit uses (FIT_SEEDS), run 200 tau before their
average, each target's sigma its seeds' standard error (their steady verdicts reported);
the fit starts at mu = 0.5 and runs until converged or max_iterations evaluations. Table
and JSON in experiments/results/flow_rule_fit.{md,json} (`--name` another stem); both
rewritten after each truth's targets and after every iteration of its fit, so a run
stopped part way keeps what it had done (its targets reusable by `--targets-from`); each
fit's run file (`calibrate.fitfile`: evaluations and the piles' warm states) is kept in
experiments/results/cache/flow_rule_fit/, and `--resume` continues a stopped run from its
results and run files (losing at most the iteration in flight). `--at-truth` also runs the
fit's piles at the truth by the targets' protocol: the offset of the data from the best fit
the fit's piles allow (chi2 per row about 1 when the piles' errors cover it). `--base-seed`
puts every pile, the data's and the fit's, on one rough base (their fills still differ).

    python experiments/flow_rule_fit.py [--truths 0.3 0.7] [--box 20 10 --name flow_rule_fit_20x10]
        [--thetas 24 25 26] [--heights 10] [--base-seed B] [--resume] [--at-truth]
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

CONFIG = dict(lx=10.0, ly=5.0, base="rough", polydispersity=0.15, heights=(10.0,), thetas=(23.0, 24.0, 25.0),
              material=dict(k_n=2e4, gamma_n=50.0, dt=6.25e-4, normal="hooke"),  # flow_rule_gradients' grain
              settle_steps=100_000, develop_steps=96_000, relax_steps=24_000, average_steps=48_000,
              sample_every=800, start=0.5, max_iterations=7, probe=0.1, max_step=0.2, max_extensions=0,
              target_develop_steps=320_000,  # 200 tau: 10 flow times h/V for V >= 0.5 (the steady verdict)
              base_seed=None)  # None: each seed its own rough base; an integer: every pile (data and fit) on that one
ADDED = dict(base_seed=None)  # options added since the first runs: what a results file without them ran with
TARGET_SEEDS = (10, 11)
FIT_SEEDS = (0, 1)


def _setup(seeds, develop_steps):
    from calibrate.setup import ChuteSetup
    c = CONFIG
    return ChuteSetup(lx=c["lx"], ly=c["ly"], base=c["base"], polydispersity=c["polydispersity"], seeds=seeds,
                      base_seed=c["base_seed"], material=dict(c["material"]), settle_steps=c["settle_steps"],
                      develop_steps=develop_steps,
                      relax_steps=c["relax_steps"], average_steps=c["average_steps"], sample_every=c["sample_every"],
                      max_extensions=c["max_extensions"])


def _rows():
    return [(t, h) for h in CONFIG["heights"] for t in CONFIG["thetas"]]


def synthetic_targets(mu, seeds=TARGET_SEEDS):
    """Targets measured on `seeds`' piles (default TARGET_SEEDS) at friction mu:
    (FlowRuleTargets, the evaluation, the model)."""
    from calibrate.chutes import ChuteModel
    from calibrate.targets import FlowRuleTargets
    rows = _rows()
    probe = FlowRuleTargets([t for t, _ in rows], [h for _, h in rows], np.ones(len(rows)), source="synthetic")
    model = ChuteModel.build(probe, _setup(seeds, CONFIG["target_develop_steps"]), {"mu": mu})
    ev = model.evaluate({"mu": mu})
    return FlowRuleTargets(probe.theta_deg, probe.h, ev.mean_vx, ev.sem, source=f"synthetic mu = {mu:g}"), ev, model


def _target_keys(c):
    """What the targets depend on (not the fit's run lengths, extensions or iterations)."""
    return {k: c[k] for k in ("lx", "ly", "base", "polydispersity", "heights", "thetas", "material", "settle_steps",
                              "average_steps", "sample_every", "target_develop_steps", "base_seed")}


def _read(path):
    """A results file of this script, its config completed with `ADDED`."""
    with open(path) as f:
        saved = json.load(f)
    return dict(saved, config={**ADDED, **saved["config"]})


def earlier_targets(path, mu_true):
    """The targets of truth `mu_true` from an earlier results file of this script with the
    same chutes and target runs (`_target_keys`): (FlowRuleTargets, steady, reasons,
    particle-steps, per-seed values or None), or None when it has none."""
    saved = _read(path)
    if json.loads(json.dumps(_target_keys(saved["config"]))) != json.loads(json.dumps(_target_keys(CONFIG))):
        raise SystemExit(f"--targets-from {path}: its chutes or target runs differ from this run's")
    for r in saved["results"]:
        if r["mu_true"] == mu_true:
            t = r["targets"]
            return _saved_targets(r), t["steady"], t["reasons"], r["target_particle_steps"], t.get("per_seed")
    return None


def _saved_targets(r):
    """The FlowRuleTargets of a results entry `r`."""
    from calibrate.targets import FlowRuleTargets
    t = r["targets"]
    return FlowRuleTargets(t["theta_deg"], t["h"], t["mean_vx"], t["sigma"], source=f"synthetic mu = {r['mu_true']:g}")


def run_file(name, mu_true):
    """Where the fit of truth `mu_true` in the run `name` keeps its `calibrate.fitfile`."""
    return os.path.join(H.CACHE, "flow_rule_fit", f"{name}_mu{mu_true:g}.h5")


def _fit_settings(c):
    return dict(fit=["mu"], start={"mu": c["start"]}, probe=c["probe"], max_step=c["max_step"],
                max_iterations=c["max_iterations"], float64=False)


def recover(mu_true, log, save, path, targets_from=None, earlier_result=None):
    """The fit of truth `mu_true`; `save(result)` is called with the result so far after
    the targets and after every iteration (`complete` False), then with the final one;
    `path` its run file (rewritten after every iteration). `earlier_result`: this truth's
    entry of a stopped run, continued from its targets and (when it has iterations) from
    the run file's evaluations and warm states."""
    from calibrate.chutes import ChuteModel
    t0 = time.perf_counter()
    if earlier_result is not None:
        return _resume(earlier_result, log, save, path, t0)
    earlier = targets_from and earlier_targets(targets_from, mu_true)
    if earlier:
        targets, steady, reasons, target_particle_steps, per_seed = earlier
        log(f"targets at mu = {mu_true} from {targets_from}")
    else:
        targets, truth_ev, truth_model = synthetic_targets(mu_true)
        steady, reasons = truth_ev.steady.tolist(), list(truth_ev.reasons)
        per_seed = truth_ev.per_seed.tolist()
        target_particle_steps = truth_model.settle_particle_steps + truth_ev.particle_steps
    log(f"targets at mu = {mu_true}: V = {np.round(targets.mean_vx, 4).tolist()} +- "
        f"{np.round(targets.sigma, 4).tolist()}, steady {steady} ({time.perf_counter() - t0:.0f} s)")
    c = CONFIG
    result = dict(mu_true=mu_true, complete=False,
                  targets=dict(theta_deg=targets.theta_deg.tolist(), h=targets.h.tolist(),
                               mean_vx=targets.mean_vx.tolist(), sigma=targets.sigma.tolist(),
                               steady=steady, reasons=reasons, per_seed=per_seed),
                  targets_from=targets_from if earlier else None, target_particle_steps=target_particle_steps,
                  iterations=[])
    save(result)
    setup = _setup(FIT_SEEDS, c["develop_steps"])
    model = ChuteModel.build(targets, setup, {"mu": c["start"]})
    return _fit(result, targets, setup, model, [], log, save, path, t0)


def _resume(result, log, save, path, t0):
    """Continues `result` (a stopped run's entry of one truth) from its run file."""
    from calibrate import fitfile
    from calibrate.chutes import ChuteModel
    mu_true, c = result["mu_true"], CONFIG
    targets = _saved_targets(result)
    t0 -= result.get("wall_s", 0.0)  # the stopped run's time counts
    if result["iterations"]:
        if not os.path.exists(path):
            raise SystemExit(f"--resume: {path} (the run file of mu = {mu_true:g}'s fit) is gone: run again "
                             "without --resume (--targets-from keeps the targets)")
        _, setup, _, _, evaluations, _, read_model = fitfile.read(path)
        if len(evaluations) != len(result["iterations"]):
            raise SystemExit(f"--resume: {path} holds {len(evaluations)} iteration(s), the results file "
                             f"{len(result['iterations'])}: not the same fit")
        model = read_model()
        log(f"resuming mu = {mu_true:g}: {len(evaluations)} iteration(s) done")
    else:
        setup, evaluations = _setup(FIT_SEEDS, c["develop_steps"]), []
        log(f"resuming mu = {mu_true:g}: its targets were done, its fit not started")
        model = ChuteModel.build(targets, setup, {"mu": c["start"]})
    return _fit(result, targets, setup, model, evaluations, log, save, path, t0)


def _fit(result, targets, setup, model, history, log, save, path, t0):
    """The secant fit of `result`'s truth from `history`; run file and results rewritten
    after every iteration."""
    from calibrate import fitfile
    from calibrate.secant import fit
    c, mu_true = CONFIG, result["mu_true"]
    os.makedirs(os.path.dirname(path), exist_ok=True)

    def summary(evs, p):
        fitted = evs[-1].point["mu"]
        return dict(fitted=fitted, error=(fitted - mu_true) / mu_true, sigma_mu=p.sigma and p.sigma["mu"],
                    identifiable=p.identifiable["mu"], converged=p.converged, reason=p.reason,
                    simulations=sum(e.simulations for e in evs),
                    particle_steps=model.settle_particle_steps + sum(e.particle_steps for e in evs),
                    cold_particle_steps=model.settle_particle_steps + evs[0].particle_steps,
                    warm_particle_steps=evs[1].particle_steps if len(evs) > 1 else None,
                    fit_wall_s=sum(e.wall_time for e in evs), wall_s=time.perf_counter() - t0)

    def checkpoint(evs, p):
        fitfile.write(path, _fit_settings(c), setup, targets, model, evs)
        ev = evs[-1]
        result["iterations"].append(dict(
            iteration=len(evs), mu=ev.point["mu"], loss=p.loss, steady=int(ev.steady.sum()),
            mean_vx=ev.mean_vx.tolist(), sem=ev.sem.tolist(), per_seed=ev.per_seed.tolist(), next_mu=p.next_point["mu"],
            step=p.step and p.step["mu"], sigma_mu=p.sigma and p.sigma["mu"], reason=p.reason,
            wall_s=ev.wall_time, particle_steps=ev.particle_steps))
        result.update(summary(evs, p))
        save(result)
        log(f"  iteration {len(evs)}: mu = {ev.point['mu']:.4f}, loss {p.loss:.3g}, "
            f"steady {int(ev.steady.sum())}/{len(ev.steady)}, next {p.next_point['mu']:.4f} ({p.reason}) "
            f"[{ev.wall_time:.0f} s]")

    fit(model, {"mu": c["start"]}, targets.mean_vx, targets.sigma, max_iterations=c["max_iterations"],
        history=history, checkpoint=checkpoint, probe=c["probe"], max_step=c["max_step"])
    result.update(complete=True, wall_s=time.perf_counter() - t0)  # the rest as the last checkpoint wrote it
    save(result)
    return result


def fit_piles_at_truth(result, log):
    """The fit's piles (FIT_SEEDS) run at the truth by the targets' own protocol: how far
    the best the fit could do is from its data, whatever the fit's steps. Per row V, sem,
    steady and z = (V - V_data) / sqrt(sem^2 + sigma^2); chi2 / n over the rows (about 1
    when the piles' errors cover their differences)."""
    t0 = time.perf_counter()
    t = result["targets"]
    _, ev, model = synthetic_targets(result["mu_true"], FIT_SEEDS)
    z = (ev.mean_vx - np.asarray(t["mean_vx"])) / np.sqrt(ev.sem ** 2 + np.asarray(t["sigma"]) ** 2)
    out = dict(mean_vx=ev.mean_vx.tolist(), sem=ev.sem.tolist(), per_seed=ev.per_seed.tolist(),
               steady=ev.steady.tolist(), z=z.tolist(),
               chi2_per_row=float(np.mean(z ** 2)), particle_steps=model.settle_particle_steps + ev.particle_steps,
               wall_s=time.perf_counter() - t0)
    log(f"fit piles at mu = {result['mu_true']:g}: V = {np.round(ev.mean_vx, 4).tolist()} +- "
        f"{np.round(ev.sem, 4).tolist()}, z = {np.round(z, 2).tolist()} ({out['wall_s']:.0f} s)")
    return out


def _identifiable(r):
    """The last proposal's verdict (secant.Proposal.identifiable); results written before
    that key was stored (2026-12-23) carry it only in the reason text."""
    if "identifiable" in r:
        return r["identifiable"]
    return r["sigma_mu"] is not None and not r["reason"].startswith(("dV/dmu not resolved", "one evaluation"))


def _summary_row(r):
    """One truth's row of the summary table; a fit in flight or stopped (`complete` False:
    the results are rewritten after every iteration) says so in its `converged` cell."""
    if not r["iterations"]:
        return [r["mu_true"], *["-"] * 5, "none yet (targets only)", "-", "-", "-"]
    converged = "yes" if r["converged"] else "no"
    return [r["mu_true"], f"{r['fitted']:.4f}", f"{100 * r['error']:+.1f}%", "yes" if abs(r["error"]) <= 0.05 else "no",
            f"{r['sigma_mu']:.3f}" if _identifiable(r) else "n/a (slope not resolved)",
            converged if r.get("complete", True) else f"{converged} (fit in flight or stopped)",
            len(r["iterations"]), r["simulations"], f"{r['particle_steps']:.3g}", f"{r['fit_wall_s']:.0f}"]


def markdown(results, machine, c, command):
    lines = ["# Recovery of mu from synthetic flow-rule data (secant fit)", "",
             f"`{command}`", "",
             *H.machine_lines(machine), "",
             f"Chutes: {c['lx']:g} x {c['ly']:g} d, {c['base']} base, polydispersity {c['polydispersity']:g}, "
             f"h = {', '.join(f'{h:g}' for h in c['heights'])} d, theta = "
             f"{', '.join(f'{t:g}' for t in c['thetas'])} deg; k_n = {c['material']['k_n']:g}, gamma_n = "
             f"{c['material']['gamma_n']:g}, dt = {c['material']['dt']:g}. Targets from seeds {TARGET_SEEDS}, "
             f"({c['target_develop_steps']} + {c['average_steps']} steps), the fit on seeds {FIT_SEEDS}"
             + (f", every pile on the rough base of seed {c['base_seed']} (the fills differ)" if c["base_seed"]
                is not None else " (each seed its own base)") + "; "
             f"first evaluation {c['develop_steps']} + {c['average_steps']} steps, "
             f"later ones {c['relax_steps']} + {c['average_steps']} (warm start)"
             + (f", a member not steady runs up to {c['max_extensions']} further windows of {c['average_steps']} "
                "(measured on the last)" if c.get("max_extensions") else "")
             + f"; start mu = {c['start']}, at most {c['max_iterations']} iterations.", "",
             *H.table(["mu true", "fitted", "error", "within 5%", "sigma_mu", "converged", "iterations",
                       "simulations", "particle-steps", "fit wall s"],
                      [_summary_row(r) for r in results]), ""]
    for r in results:
        t = r["targets"]
        lines += [f"## mu = {r['mu_true']}" + ("" if r.get("complete", True) else " (in progress or stopped)"), "",
                  "Targets: " + "; ".join(f"theta {a:g}, h {h:g}: {v:.4f} +- {s:.4f}{'' if st else ' (not steady)'}"
                                          for a, h, v, s, st in zip(t["theta_deg"], t["h"], t["mean_vx"], t["sigma"],
                                                                    t["steady"])), ""]
        a = r.get("fit_piles_at_truth")
        if a:
            lines += [f"The fit's piles (seeds {FIT_SEEDS}) at the truth, by the targets' protocol (`--at-truth`): "
                      + "; ".join(f"theta {th:g}: {v:.4f} +- {e:.4f}{'' if st else ' (not steady)'}, z = {zz:+.2f}"
                                  for th, v, e, st, zz in zip(t["theta_deg"], a["mean_vx"], a["sem"], a["steady"],
                                                              a["z"]))
                      + f"; chi2 per row {a['chi2_per_row']:.2f} ({a['particle_steps']:.3g} particle-steps, "
                      f"{a['wall_s']:.0f} s).", ""]
        if not r["iterations"]:
            continue
        lines += [f"Warm start: a cold evaluation (settling + development + averaging) {r['cold_particle_steps']:.3g} "
                  f"particle-steps, a warm one {r['warm_particle_steps'] or float('nan'):.3g}.", "",
                  *H.table(["iteration", "mu", "loss", "steady", "mean_vx", "next mu", "reason"],
                           [[i["iteration"], f"{i['mu']:.4f}", f"{i['loss']:.3g}", i["steady"],
                             ", ".join(f"{v:.3f}" for v in i["mean_vx"]), f"{i['next_mu']:.4f}", i["reason"]]
                            for i in r["iterations"]]), ""]
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--truths", type=float, nargs="+", default=[0.3, 0.7])
    ap.add_argument("--box", type=float, nargs=2, metavar=("LX", "LY"), default=[CONFIG["lx"], CONFIG["ly"]],
                    help="the chutes' periodic box in d (default 10 5)")
    ap.add_argument("--name", default="flow_rule_fit",
                    help="results stem under experiments/results/ (default flow_rule_fit)")
    ap.add_argument("--max-extensions", type=int, default=CONFIG["max_extensions"],
                    help="further averaging windows of a member not steady (ChuteSetup.max_extensions; default 0)")
    ap.add_argument("--max-iterations", type=int, default=CONFIG["max_iterations"],
                    help=f"evaluations per fit (default {CONFIG['max_iterations']})")
    ap.add_argument("--targets-from", default=None, metavar="JSON",
                    help="reuse each truth's targets from an earlier results file of the same chutes")
    ap.add_argument("--thetas", type=float, nargs="+", default=list(CONFIG["thetas"]), metavar="DEG",
                    help=f"the targets' angles (default {' '.join(f'{t:g}' for t in CONFIG['thetas'])})")
    ap.add_argument("--heights", type=float, nargs="+", default=list(CONFIG["heights"]), metavar="H",
                    help=f"the targets' layers in d (default {' '.join(f'{h:g}' for h in CONFIG['heights'])})")
    ap.add_argument("--base-seed", type=int, default=None, metavar="B",
                    help="every pile, the data's and the fit's, on the rough base of seed B (ChuteSetup.base_seed); "
                         "default: each seed its own base")
    ap.add_argument("--resume", action="store_true",
                    help="continue the stopped run of this --name (its results and run files) with the same options")
    ap.add_argument("--at-truth", action="store_true",
                    help="after each fit, run the fit's piles at the truth by the targets' protocol (the data's "
                         "offset from the best fit possible); with --resume, added to finished fits")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite the .md from the saved .json")
    args = ap.parse_args()
    if min(args.box) <= 0:
        ap.error(f"--box: LX and LY must be > 0 d, got {args.box}")
    if args.max_extensions < 0 or args.max_iterations < 1:
        ap.error("--max-extensions must be >= 0 and --max-iterations >= 1")
    if not all(0 < t < 90 for t in args.thetas):
        ap.error(f"--thetas: every angle must be in (0, 90) deg, got {args.thetas}")
    if not all(h > 0 for h in args.heights):
        ap.error(f"--heights: every thickness must be > 0 d, got {args.heights}")
    if args.base_seed is not None and args.base_seed < 0:
        ap.error(f"--base-seed must be an integer >= 0, got {args.base_seed}")
    if args.resume and args.targets_from:
        ap.error("--resume continues a run with its own targets: drop --targets-from")
    json_path, md_path = H.results_path(args.name + ".json"), H.results_path(args.name + ".md")
    if args.markdown_only:
        saved = _read(json_path)
        print(H.write_text(md_path, markdown(saved["results"], saved["machine"], saved["config"],
                                             saved.get("command", "python experiments/flow_rule_fit.py --truths "
                                                       + " ".join(str(r["mu_true"]) for r in saved["results"])))))
        return
    command = "python experiments/flow_rule_fit.py " + shlex.join(sys.argv[1:])  # as run
    CONFIG.update(lx=args.box[0], ly=args.box[1], max_extensions=args.max_extensions,
                  max_iterations=args.max_iterations, thetas=tuple(args.thetas), heights=tuple(args.heights),
                  base_seed=args.base_seed)
    if args.targets_from and os.path.abspath(args.targets_from) == os.path.abspath(json_path):
        ap.error("--targets-from must not be this run's own results file (--name): it is rewritten")
    stopped = _stopped_run(json_path, args) if args.resume else {}
    if not args.resume and os.path.exists(json_path):
        with open(json_path) as f:
            if not all(r.get("complete", True) for r in json.load(f)["results"]):
                ap.error(f"{json_path} holds a stopped run: continue it with --resume (and its options), "
                         "or give another --name")
        for mu in args.truths:
            if os.path.exists(run_file(args.name, mu)):
                os.remove(run_file(args.name, mu))  # a new run of this name: its old run files go with its results
    from jaxdem.backend import use_cpu_devices
    use_cpu_devices(min(os.cpu_count() or 1, len(FIT_SEEDS) * len(_rows())))
    machine = stopped.get("machine") or H.machine_info()
    command = stopped.get("command", command) + (f" (resumed: {command})" if args.resume else "")
    log = lambda text: print(text, flush=True)
    results = []

    def save(result):  # the truths done and the one in flight, rewritten as it goes
        so_far = results + [result]
        H.write_json(json_path, dict(config=CONFIG, machine=machine, command=command, results=so_far))
        H.write_text(md_path, markdown(so_far, machine, CONFIG, command))

    earlier = {r["mu_true"]: r for r in stopped.get("results", [])}
    for mu in args.truths:
        r = earlier.get(mu)
        if r is not None and r.get("complete", True):
            log(f"mu = {mu:g}: done in the stopped run (kept)")
        else:
            r = recover(mu, log, save, run_file(args.name, mu), args.targets_from, r)
        if args.at_truth and "fit_piles_at_truth" not in r:
            r["fit_piles_at_truth"] = fit_piles_at_truth(r, log)
            save(r)
        results.append(r)
    print(open(md_path).read())


def _stopped_run(json_path, args):
    """The saved results of the run `--resume` continues, checked to be this run's (the
    same chutes, fit options and truths; --max-iterations may differ)."""
    if not os.path.exists(json_path):
        raise SystemExit(f"--resume: no results file {json_path} (--name {args.name}) to continue")
    saved = _read(json_path)
    same = lambda c: json.loads(json.dumps({k: v for k, v in c.items() if k != "max_iterations"}))
    if same(saved["config"]) != same(CONFIG):
        diff = sorted(k for k in CONFIG if same(saved["config"]).get(k) != same(CONFIG).get(k))
        raise SystemExit(f"--resume: {json_path} was run with other options ({', '.join(diff)} differ): "
                         "give the same ones, or a new --name")
    unknown = [r["mu_true"] for r in saved["results"] if r["mu_true"] not in args.truths]
    if unknown:
        raise SystemExit(f"--resume: {json_path} also holds truths {unknown}: give --truths with them")
    return saved


if __name__ == "__main__":
    main()
