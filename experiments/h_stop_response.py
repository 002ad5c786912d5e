"""What an h_stop row of `jaxdem calibrate flow-rule` measures: the stop angle of a layer
whose tilt is lowered slowly (calibrate.stops), against friction mu and the ramp rate.

One h_stop row (theta = 22 deg, h_stop = H) on the flow-rule fit's chute (10 x 5 d, rough
base, polydispersity 0.15, k_n = 2e4, dt = 6.25e-4: experiments/flow_rule_fit.py's grain),
SEEDS piles settled once at mu = 0.5; for each (mu, ramp rate) a fresh copy of the
model measures twice in a row (the fit's cold evaluation, then a warm one from the state
the first left at the top of the ramp). Reported per case: the seeds' stop angles, their
mean and error (what the fit uses), the cost; and the response d theta_stop / d mu from
the mu cases against the seeds' error: how well one row can pin mu.

    python experiments/h_stop_response.py [--h-stop 8] [--quick]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import time

import numpy as np

import harness as H

CONFIG = dict(lx=10.0, ly=5.0, base="rough", polydispersity=0.15, theta=22.0, margin=4.0,
              material=dict(k_n=2e4, gamma_n=50.0, dt=6.25e-4, normal="hooke"),
              settle_steps=100_000, develop_steps=32_000, relax_steps=16_000, sample_every=800)
SEEDS = (0, 1, 2, 3)
CASES = [(0.3, 0.1), (0.5, 0.1), (0.7, 0.1), (0.5, 0.05), (0.5, 0.2)]  # (mu, rate deg/tau)


def _setup(rate, seeds):
    from calibrate.setup import ChuteSetup
    c = CONFIG
    return ChuteSetup(lx=c["lx"], ly=c["ly"], base=c["base"], polydispersity=c["polydispersity"], seeds=seeds,
                      material=dict(c["material"]), settle_steps=c["settle_steps"], develop_steps=c["develop_steps"],
                      relax_steps=c["relax_steps"], average_steps=c["sample_every"] * 10,
                      sample_every=c["sample_every"], stop_margin=c["margin"], stop_rate=rate)


def run(h_stop, cases, seeds, log):
    from calibrate.stops import StopModel
    from calibrate.targets import FlowRuleTargets
    c = CONFIG
    rows = FlowRuleTargets([24.0], [10.0], [1.0], None, [c["theta"]], [h_stop], source="h_stop row")
    t0 = time.perf_counter()
    base = StopModel.build(rows, _setup(0.1, seeds), {"mu": 0.5})
    build_s = time.perf_counter() - t0
    log(f"built {len(seeds)} piles of h = {h_stop:g} d in {build_s:.0f} s")
    out = []
    for mu, rate in cases:
        model = copy.deepcopy(base)
        model.setup = _setup(rate, seeds)
        evaluations = []
        for k in range(2):
            t0 = time.perf_counter()
            theta, sem, stopped, reasons, steps, angles = model.measure({"mu": mu})
            per_seed = angles[0]
            evaluations.append(dict(evaluation=k + 1, theta_stop=float(theta[0]), sem=float(sem[0]),
                                    stopped=bool(stopped[0]), reason=reasons[0], seeds=per_seed,
                                    particle_steps=steps, wall_s=time.perf_counter() - t0))
            log(f"mu {mu}, rate {rate}: evaluation {k + 1}: theta_stop {theta[0]:.3f} +- {sem[0]:.3f} "
                f"(seeds {np.round(per_seed, 2).tolist()}) {reasons[0]} [{evaluations[-1]['wall_s']:.0f} s]")
        out.append(dict(mu=mu, rate=rate, evaluations=evaluations))
    return dict(h_stop=h_stop, build_s=build_s, cases=out)


def responses(cases, key):
    """Secant slopes d theta_stop / d mu between neighbouring mu at rate 0.1 from the
    `key`-th evaluation: [(mu_a, mu_b, slope, its standard error, censored)], censored when
    a layer of either case did not stop inside the ramp (its angle is then the ramp's end:
    the slope a bound, not a value)."""
    pts = sorted((c["mu"], c["evaluations"][key]) for c in cases if c["rate"] == 0.1)
    return [(a, b, (eb["theta_stop"] - ea["theta_stop"]) / (b - a), np.hypot(ea["sem"], eb["sem"]) / (b - a),
             not (ea["stopped"] and eb["stopped"])) for (a, ea), (b, eb) in zip(pts, pts[1:])]


def markdown(result, machine, command):
    c = CONFIG
    lines = ["# The stop angle of an h_stop row against friction and ramp rate", "", f"`{command}`", "",
             *H.machine_lines(machine), "",
             f"Row: theta = {c['theta']:g} deg, h_stop = {result['h_stop']:g} d; chute {c['lx']:g} x {c['ly']:g} d, "
             f"{c['base']} base, polydispersity {c['polydispersity']:g}, k_n = {c['material']['k_n']:g}, gamma_n = "
             f"{c['material']['gamma_n']:g}, dt = {c['material']['dt']:g}; ramp from theta + {c['margin']:g} to "
             f"theta - {c['margin']:g} deg, one sample = {c['sample_every']} steps; evaluation 1 develops "
             f"{c['develop_steps']} steps at the top of the ramp, evaluation 2 relaxes {c['relax_steps']} from the "
             f"state evaluation 1 left there (the fit's warm start). Piles built once ({result['build_s']:.0f} s).",
             "", *H.table(["mu", "rate (deg/tau)", "evaluation", "theta_stop per seed (deg)", "theta_stop (deg)",
                           "all stopped", "particle-steps", "wall s"],
                          [[cs["mu"], cs["rate"], e["evaluation"], ", ".join(f"{a:.2f}" for a in e["seeds"]),
                            f"{e['theta_stop']:.2f} +- {e['sem']:.2f}", "yes" if e["stopped"] else "no: " + e["reason"],
                            f"{e['particle_steps']:.3g}", f"{e['wall_s']:.0f}"]
                           for cs in result["cases"] for e in cs["evaluations"]]), ""]
    for key, name in ((0, "cold"), (1, "warm")):
        lines.append(f"- d theta_stop / d mu at rate 0.1, {name} evaluations: " + "; ".join(
            f"{a:g} to {b:g}: {'at least ' if censored else ''}{slope:.1f} +- {se:.1f} deg per unit mu"
            + (" (a layer did not stop inside the ramp: its angle is the ramp's end)" if censored else "")
            for a, b, slope, se, censored in responses(result["cases"], key)) + ".")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--h-stop", type=float, default=8.0)
    ap.add_argument("--quick", action="store_true", help="two seeds, the mu cases only (a check of the script)")
    ap.add_argument("--markdown-only", action="store_true", help="rewrite the .md from the saved .json")
    args = ap.parse_args()
    path = H.results_path("h_stop_response.json")
    if args.markdown_only:
        with open(path) as f:
            saved = json.load(f)
        print(H.write_text(H.results_path("h_stop_response.md"), markdown(saved["result"], saved["machine"],
                                                                          saved["command"])))
        return
    seeds = SEEDS[:2] if args.quick else SEEDS
    cases = CASES[:3] if args.quick else CASES
    from jaxdem.backend import use_cpu_devices
    use_cpu_devices(min(os.cpu_count() or 1, len(seeds)))
    machine = H.machine_info()
    command = "python experiments/h_stop_response.py" + (f" --h-stop {args.h_stop:g}" if args.h_stop != 8 else "") + \
        (" --quick" if args.quick else "")
    result = run(args.h_stop, cases, seeds, lambda text: print(text, flush=True))
    H.write_json(path, dict(config=CONFIG, seeds=seeds, machine=machine, command=command, result=result))
    print(H.write_text(H.results_path("h_stop_response.md"), markdown(result, machine, command)))


if __name__ == "__main__":
    main()
