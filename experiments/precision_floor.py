"""The kinetic-energy floor that position round-off puts under a settling pile: the same
pile in float32 and in float64.

N = 300 frictionless unit grains, the all-at-once loose fill of `jaxdem pack` in a
periodic 6 x 6 d box over a floor (top ~10 d), Hooke k_n = 2e5, e_n = 0.88 (gamma_n from
the closed form, as experiments/silbert2002.py), dt = t_c/40. The fill is built in
float64; a float32 copy of it (every floating array cast) runs the same steps. Every 5 tau
for 100 tau: the translational kinetic energy per grain, and at the end `measure`'s z
without rattlers and rattler fraction. One grain's weight is an overlap of 5e-6 d at this
k_n, a few float32 round-off steps at z ~ 10 d (eps 1.2e-7 x 10 d): `container.build`
refuses such a float32 pile; this script is why.

Writes experiments/results/precision_floor.{json,md}.

Run: python experiments/precision_floor.py [--results DIR]   (~5 min on 2 cores)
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
from harness import (hooke_damping, machine_info, machine_lines, results_path, table, write_json,  # noqa: E402
                     write_text)

import jaxdem as jd  # noqa: E402
from jaxdem.scenes import container as P  # noqa: E402
from jaxdem.scenes.packing import translational_energy_per_grain  # noqa: E402

N, LX, K_N, E_N = 300, 6.0, 2e5, 0.88
SAMPLE, TOTAL = 5.0, 100.0  # tau


def _cast(tree, dtype):
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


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
    out = {}
    for name, dtype in (("float64", jnp.float64), ("float32", jnp.float32)):
        params, state = _cast(start.params, dtype), _cast(start.state, dtype)
        ke = []
        for _ in range(int(TOTAL / SAMPLE)):
            state, _, _ = jd.run(start.scene, params, state, steps, chunk=steps // 5)
            ke.append(translational_energy_per_grain(state))
        m = P.measure(dataclasses.replace(start, params=params, state=state, steps=len(ke) * steps, settled=False,
                                          reason="a fixed run"))
        out[name] = dict(ke=ke, z_mean_no_rattlers=m["z_mean_no_rattlers"], rattler_fraction=m["rattler_fraction"],
                         phi=m["phi"], position_step=float(np.finfo(np.dtype(dtype)).eps * m["z_top"]))
        print(name, " ".join(f"{x:.2g}" for x in ke), flush=True)
    write_json(results_path("precision_floor.json", args.results),
               dict(machine=machine, n=N, lx=LX, k_n=K_N, e_n=E_N, gamma_n=gamma_n, dt=dt, runs=out))
    times = [SAMPLE * (i + 1) for i in range(int(TOTAL / SAMPLE))]
    lines = ["# The kinetic-energy floor of position round-off: one pile in float32 and float64", "",
             f"N = {N} frictionless unit grains, the loose fill of `jaxdem pack` in a periodic {LX:g} x {LX:g} d box "
             f"over a floor, Hooke k_n = {K_N:g}, e_n = {E_N:g} (gamma_n = {gamma_n:.4g}), dt = t_c/40 = {dt:.3g} "
             "tau; the float64 fill and its float32 copy run the same steps. One grain's weight is an overlap of "
             f"{1.0 / K_N:.2g} d. `python experiments/precision_floor.py` regenerates this file.", "",
             *machine_lines(machine), "",
             "Translational kinetic energy per grain (mg d):", ""]
    lines += table(["tau", "float64", "float32"],
                   [[f"{t:g}", f"{a:.2g}", f"{b:.2g}"] for t, a, b in zip(times, out["float64"]["ke"],
                                                                        out["float32"]["ke"])])
    lines += ["", "At the end:", ""]
    lines += table(["precision", "round-off step of z at the top (d)", "phi", "z without rattlers", "rattlers"],
                   [[k, f"{r['position_step']:.2g}", f"{r['phi']:.4f}", f"{r['z_mean_no_rattlers']:.3f}",
                     f"{r['rattler_fraction']:.3f}"] for k, r in out.items()])
    print(write_text(results_path("precision_floor.md", args.results), "\n".join(lines) + "\n"))


if __name__ == "__main__":
    main()
