"""The gradients calibration uses, in float32 (plain and with compensated positions)
against float64 from the same starts (issue 18: is float32 accurate enough to calibrate?).

1. Restitution: an oblique Hooke impact of two unit spheres (k_n = 2e5, gamma_n = 50,
   mu = 0.5, k_t = 2/7 k_n, gamma_t = 0; v_n = 1, v_t = 0.5 d/tau, dt = 1e-4,
   contact_edges "window": the smooth law that calibration differentiates), the pair
   moved by X d along the normal (x), the worst axis: the overlap is the difference of
   two x coordinates. e_n, e_t and their derivatives in k_n, gamma_n, mu by forward-mode
   AD of `scenes.collision.measure` (the model of `jaxdem calibrate restitution`).
2. Chute means: the flow-rule fits' chute (10 x 5 d, rough base, polydispersity 0.15,
   h = 10 d, theta = 24 deg, k_n = 2e4, gamma_n = 50, mu = 0.5, dt = 6.25e-4 tau), built
   and flowed in float64 (20,000 settling steps, then --flow-tau of flow), M states one
   tau apart, each cast to the precision. Per state, forward-mode AD over W steps
   (`calibrate.flow_gradients`): dA/dp of the mean acceleration A of the flowing grains
   (the implicit estimator's partial) and d<V>_W/dp of their window-mean velocity, for
   p = mu, gamma_n, k_n. A precision error matters where it is comparable to the spread
   of the float64 values over the states (what an ensemble estimate averages over).

Writes experiments/results/precision_gradients.{json,md}.

Run: python experiments/precision_gradients.py [--results DIR] [--members 4]   (~10 min)
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import as_precision, machine_info, machine_lines, results_path, table, write_json, write_text  # noqa: E402

import jaxdem as jd  # noqa: E402
from jaxdem.scenes import chute as CH  # noqa: E402
from jaxdem.scenes import collision as COL  # noqa: E402
from jaxdem.engine.neighbors import OVERFLOW_BITS  # noqa: E402
from calibrate import flow_gradients as FG  # noqa: E402

PRECISIONS = (("float32", jnp.float32, False), ("float32 compensated", jnp.float32, True),
              ("float64", jnp.float64, False))
LOW = PRECISIONS[:2]
NAMES = ("k_n", "gamma_n", "mu")
XS = (0.0, 10.0, 40.0, 100.0)
WINDOWS = (48, 480)


def restitution(X, dtype, compensated):
    """e_n, e_t and d/dp of both (p in NAMES) of the impact moved by X along x."""
    col = COL.collision_setup(k_n=2e5, gamma_n=50.0, mu=0.5, v_normal=1.0, v_tangential=0.5,
                              contact_edges="window", tangential_damping=False)
    shift = jnp.asarray([X, 0.0, 0.0])
    s = col.state
    s = s.replace(position=s.position + shift,
                  neighbor=dataclasses.replace(s.neighbor, reference_position=s.neighbor.reference_position + shift))
    scene, params, state = as_precision(col.scene, col.params, s, dtype, compensated)
    col = col._replace(scene=scene)

    def outputs(x):
        p = FG.with_parameters(params, {n: x[i] for i, n in enumerate(NAMES)})
        m = COL.measure(col, p, state)
        out = jnp.stack([m["e_n"], m["e_t"]])
        return out, out

    x0 = jnp.stack([FG.parameter(params, n) for n in NAMES])
    jac, value = jax.jit(jax.jacfwd(outputs, has_aux=True))(x0)  # one collision run for both
    return dict(value=np.asarray(value, np.float64).tolist(), jacobian=np.asarray(jac, np.float64).tolist())


def chute_states(members, flow_tau):
    """M float64 flowing states of the flow-rule chute, one tau apart, as one batch."""
    config = CH.ChuteConfig(lx=10.0, ly=5.0, height=10.0, theta=24.0, base="rough", polydispersity=0.15)
    c = CH.build(config, k_n=2e4, gamma_n=50.0, mu=0.5, dt=6.25e-4, settle_steps=20_000, dtype=jnp.float64)
    dt = float(c.params.dt)
    per_tau = int(round(1.0 / dt))
    state, _, _ = jd.run(c.scene, c.params, c.state, int(round(flow_tau / dt)), chunk=per_tau * 4)
    states = []
    for _ in range(members):
        state, _, _ = jd.run(c.scene, c.params, state, per_tau, chunk=per_tau)
        states.append(state)
    scene, params, batch, _ = CH.ensemble([dataclasses.replace(c, state=s) for s in states])
    return scene, params, batch


def chute_gradients(scene, params, state, dtype, compensated, window):
    scene, params, state = as_precision(scene, params, state, dtype, compensated)
    t = time.perf_counter()
    acc = FG.acceleration_responses(scene, params, state, NAMES, window)
    win = FG.window_mean_responses(scene, params, state, NAMES, window)
    for out in (acc, win):
        if np.any(np.asarray(out["code"]) & OVERFLOW_BITS):
            raise RuntimeError("a neighbour list overflowed inside a window (grow the lists before differentiating)")
    f = lambda a: np.asarray(a, np.float64)
    return dict(V0=f(acc["V0"]).tolist(), A=f(acc["A"]).tolist(), dA_dp=f(acc["dA_dp"]).tolist(),
                V_window=f(win["V_window"]).tolist(), dV_dp=f(win["dV_dp"]).tolist(),
                wall_s=time.perf_counter() - t)


def rel(a, b):
    """|a - b| / |b| elementwise."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.abs(a - b) / np.abs(b)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--results", default=None, help="folder for the results (default experiments/results)")
    ap.add_argument("--members", type=int, default=4, help="chute states (>= 2)")
    ap.add_argument("--flow-tau", type=float, default=40.0, help="tau of flow before the first state (> 0)")
    args = ap.parse_args()
    if args.members < 2:
        ap.error(f"--members must be >= 2, got {args.members}")
    if not args.flow_tau > 0:
        ap.error(f"--flow-tau must be > 0, got {args.flow_tau}")
    machine = machine_info()
    impacts = {X: {name: restitution(X, dt, comp) for name, dt, comp in PRECISIONS} for X in XS}
    print("impacts done", flush=True)
    scene, params, state = chute_states(args.members, args.flow_tau)
    print("chute states built", flush=True)
    chutes = {W: {name: chute_gradients(scene, params, state, dt, comp, W) for name, dt, comp in PRECISIONS}
              for W in WINDOWS}
    write_json(results_path("precision_gradients.json", args.results),
               dict(machine=machine, names=NAMES, impacts={str(X): v for X, v in impacts.items()},
                    chutes={str(W): v for W, v in chutes.items()}, members=args.members, flow_tau=args.flow_tau))

    g = lambda x: f"{x:.2g}"
    lines = ["# Calibration gradients in float32 against float64", "",
             "`python experiments/precision_gradients.py` regenerates this file (settings in its docstring).", "",
             *machine_lines(machine), "",
             "## Restitution: oblique impact moved by X d along the normal", "",
             "Relative difference from float64 at the same X (float64's own values first):", ""]
    rows = []
    for X in XS:
        ref = impacts[X]["float64"]
        v64, j64 = np.asarray(ref["value"]), np.asarray(ref["jacobian"])
        rows.append([f"{X:g}", "float64", f"{v64[0]:.6f}", f"{v64[1]:.6f}"]
                    + [f"{j64[0, i]:.4g}" for i in range(len(NAMES))] + [f"{j64[1, i]:.4g}" for i in range(len(NAMES))])
        for name, _, _ in LOW:
            v, j = np.asarray(impacts[X][name]["value"]), np.asarray(impacts[X][name]["jacobian"])
            rows.append(["", name] + [g(x) for x in rel(v, v64)] + [g(x) for x in rel(j[0], j64[0])]
                        + [g(x) for x in rel(j[1], j64[1])])
    lines += table(["X (d)", "precision", "e_n", "e_t"] + [f"de_n/d{n}" for n in NAMES] + [f"de_t/d{n}" for n in NAMES],
                   rows)
    lines += ["", f"## Chute means: {args.members} flowing states of the flow-rule chute, one tau apart", "",
              "Per quantity and window W: float64's mean over the states +- their standard deviation, then the "
              "largest relative difference of each float32 over the states, and that difference as a fraction "
              "of float64's spread (std over the states):", ""]
    rows = []
    for W in WINDOWS:
        ref = chutes[W]["float64"]
        quantities = [("A", np.asarray(ref["A"])[:, None], "A")] + [
            (f"dA/d{n}", np.asarray(ref["dA_dp"])[:, [i]], ("dA_dp", i)) for i, n in enumerate(NAMES)] + [
            ("<V>_W", np.asarray(ref["V_window"])[:, None], "V_window")] + [
            (f"d<V>_W/d{n}", np.asarray(ref["dV_dp"])[:, [i]], ("dV_dp", i)) for i, n in enumerate(NAMES)]
        for label, ref_col, key in quantities:
            r = ref_col[:, 0]
            row = [str(W), label, f"{r.mean():.4g} +- {r.std(ddof=1):.2g}"]
            for name, _, _ in LOW:
                out = chutes[W][name]
                low = np.asarray(out[key])[:, None] if isinstance(key, str) else np.asarray(out[key[0]])[:, [key[1]]]
                low = low[:, 0]
                row += [g(rel(low, r).max()), g(np.abs(low - r).max() / r.std(ddof=1))]
            rows.append(row)
    header = ["W (steps)", "quantity", "float64 (mean +- std over states)"]
    for name, _, _ in LOW:
        header += [f"{name}: max rel. diff", f"{name}: max diff / std"]
    lines += table(header, rows)
    lines += ["", "Wall s per precision and window (both responses, compile included): " + "; ".join(
        f"W = {W} {name} {chutes[W][name]['wall_s']:.0f}" for W in WINDOWS for name, _, _ in PRECISIONS), ""]
    text = "\n".join(lines)
    write_text(results_path("precision_gradients.md", args.results), text)
    print(text)


if __name__ == "__main__":
    main()
