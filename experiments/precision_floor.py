"""The kinetic-energy floor that position round-off puts under a settling pile: the same
pile in float32, in float32 with compensated positions and in float64.

N = 300 frictionless unit grains, the all-at-once loose fill of `jaxdem pack` in a
periodic 6 x 6 d box over a floor (top ~10 d), Hooke k_n = 2e5, e_n = 0.88 (gamma_n from
the closed form, as experiments/silbert2002.py), dt = t_c/40. The fill is built in
float64; a float32 copy of it (every floating array cast) runs the same steps, and so does
a compensated float32 copy (`Scene(compensated_positions=True)`, the float64 positions'
float32 rounding as the starting residual). Every 5 tau
for 100 tau: the translational kinetic energy per grain, and at the end `measure`'s z
without rattlers and rattler fraction. The runs part by chaos within a few tau, so two
checks follow: the float64 pile at HANDOFF tau cast to each precision and run CONTINUE tau
more (the same configuration everywhere), and the compensated run's state at BRANCH tau
continued in float64 (whether its own path is the pile's dynamics or round-off). One
grain's weight is an overlap of 5e-6 d at this
k_n, a few float32 round-off steps at z ~ 10 d (eps 1.2e-7 x 10 d): `container.build`
refuses such a float32 pile (without compensation); this script is why.

Writes experiments/results/precision_floor.{json,md}.

Run: python experiments/precision_floor.py [--results DIR]   (~10 min on 2 cores beside other work)
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import (as_precision, cast, hooke_damping, machine_info, machine_lines, results_path,  # noqa: E402
                     table, write_json, write_text)

import jaxdem as jd  # noqa: E402
from jaxdem.scenes import container as P  # noqa: E402
from jaxdem.scenes.packing import translational_energy_per_grain  # noqa: E402

N, LX, K_N, E_N = 300, 6.0, 2e5, 0.88
SAMPLE, TOTAL = 5.0, 100.0  # tau


PRECISIONS = (("float64", jnp.float64, False), ("float32", jnp.float32, False),
              ("float32 compensated", jnp.float32, True))
HANDOFF, CONTINUE, BRANCH = 50.0, 20.0, 10.0  # tau


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default=None, help="folder for the results (default experiments/results)")
    args = ap.parse_args()
    machine = machine_info()
    gamma_n, t_c = hooke_damping(K_N, E_N)
    dt = t_c / 40.0
    start = P.build(P.PackConfig("box", n=N, lx=LX, ly=LX), k_n=K_N, gamma_n=gamma_n, mu=0.0, dt=dt,
                    friction=False, max_steps=0, dtype=jnp.float64)
    steps = int(round(SAMPLE / dt))
    out, handoff, branch = {}, None, None
    for name, dtype, compensated in PRECISIONS:
        scene, params, state = as_precision(start.scene, start.params, start.state, dtype, compensated)
        ke = []
        for k in range(int(TOTAL / SAMPLE)):
            state, _, _ = jd.run(scene, params, state, steps, chunk=steps // 5)
            ke.append(translational_energy_per_grain(state))
            if name == "float64" and (k + 1) * SAMPLE == HANDOFF:
                handoff = state
            if compensated and (k + 1) * SAMPLE == BRANCH:
                branch = state
        m = P.measure(dataclasses.replace(start, scene=scene, params=params, state=state, steps=len(ke) * steps,
                                          settled=False, reason="a fixed run"))
        out[name] = dict(ke=ke, z_mean_no_rattlers=m["z_mean_no_rattlers"], rattler_fraction=m["rattler_fraction"],
                         phi=m["phi"], position_step=float(np.finfo(np.dtype(dtype)).eps ** (2 if compensated else 1)
                                                           * m["z_top"]))
        print(name, " ".join(f"{x:.2g}" for x in ke), flush=True)
    # the same configuration in every precision: the float64 pile at HANDOFF tau, run on
    same = {}
    for name, dtype, compensated in PRECISIONS:
        scene, params, state = as_precision(start.scene, start.params, handoff, dtype, compensated)
        same[name] = []
        for _ in range(int(CONTINUE / SAMPLE)):
            state, _, _ = jd.run(scene, params, state, steps, chunk=steps // 5)
            same[name].append(translational_energy_per_grain(state))
    # the compensated run's own path: its state at BRANCH tau continued in float64 (exact positions)
    state = cast(branch, jnp.float64)
    state = state.replace(position=state.position + state.position_residual, position_residual=None)
    path = []
    for _ in range(int(CONTINUE / SAMPLE)):
        state, _, _ = jd.run(start.scene, start.params, state, steps, chunk=steps // 5)
        path.append(dict(ke=translational_energy_per_grain(state), z_top=float(np.asarray(state.position)[:, 2].max())))
    write_json(results_path("precision_floor.json", args.results),
               dict(machine=machine, n=N, lx=LX, k_n=K_N, e_n=E_N, gamma_n=gamma_n, dt=dt, runs=out,
                    same_configuration=dict(handoff_tau=HANDOFF, ke=same),
                    compensated_path_in_float64=dict(branch_tau=BRANCH, samples=path)))
    times = [SAMPLE * (i + 1) for i in range(int(TOTAL / SAMPLE))]
    lines = ["# The kinetic-energy floor of position round-off: one pile in float32, compensated float32 and "
             "float64", "",
             f"N = {N} frictionless unit grains, the loose fill of `jaxdem pack` in a periodic {LX:g} x {LX:g} d box "
             f"over a floor, Hooke k_n = {K_N:g}, e_n = {E_N:g} (gamma_n = {gamma_n:.4g}), dt = t_c/40 = {dt:.3g} "
             "tau; the float64 fill, its float32 copy and a compensated float32 copy (`Scene(compensated_positions="
             "True)`) run the same steps (the round-off step of the compensated copy is that of its residual, "
             "eps^2 z). One grain's weight is an overlap of "
             f"{1.0 / K_N:.2g} d. `python experiments/precision_floor.py` regenerates this file.", "",
             *machine_lines(machine), "",
             "Translational kinetic energy per grain (mg d):", ""]
    lines += table(["tau"] + list(out), [[f"{t:g}"] + [f"{r['ke'][k]:.2g}" for r in out.values()]
                                         for k, t in enumerate(times)])
    lines += ["", "At the end:", ""]
    lines += table(["precision", "round-off step of z at the top (d)", "phi", "z without rattlers", "rattlers"],
                   [[k, f"{r['position_step']:.2g}", f"{r['phi']:.4f}", f"{r['z_mean_no_rattlers']:.3f}",
                     f"{r['rattler_fraction']:.3f}"] for k, r in out.items()])
    lines += ["", "The runs part by chaos within a few tau (the columns differ from 10 tau on), so their ends are "
              "different piles. The same configuration in every precision: the float64 pile at "
              f"{HANDOFF:g} tau, cast (compensated: its float64 positions' rounding as the residual) and run "
              f"{CONTINUE:g} tau more; translational kinetic energy per grain (mg d):", ""]
    lines += table(["tau after"] + list(same), [[f"{SAMPLE * (k + 1):g}"] + [f"{same[n][k]:.2g}" for n in same]
                                                for k in range(len(same["float64"]))])
    lines += ["", f"The compensated run's own path: its state at {BRANCH:g} tau continued in float64 (its exact "
              "positions): kinetic energy per grain and the top grain's centre height (d) every "
              f"{SAMPLE:g} tau: " + ", ".join(f"{q['ke']:.2g} / {q['z_top']:.3f}" for q in path)
              + " (whether it keeps moving where the compensated run did is the pile's dynamics, not round-off).",
              ""]
    print(write_text(results_path("precision_floor.md", args.results), "\n".join(lines) + "\n"))


if __name__ == "__main__":
    main()
