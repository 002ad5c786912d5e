"""Calibration by gradients against a derivative-free baseline, per target kind.

For each kind (Hookean restitution; Hertzian restitution curve; oblique impacts) the
gradient fit (`calibrate.fit`, L-BFGS; Adam beside it for the Hookean cases) and
scipy's Nelder-Mead run on the same loss (`calibrate.fitting.loss`, the same optimiser
coordinates ln p and the same start), and the table lists iterations, simulations
(loss or loss+gradient evaluations, each one simulation of every row), wall time and
the final error against the known answer. Data with a known answer: the Hookean closed
form, or tables the engine generated at other settings (LAMMPS's integrator, sampled
contact edges, 5x finer steps) than the fit uses.

Nelder-Mead stops when the simplex spans less than xatol = 1e-6 in every ln p and the
loss values differ by less than fatol = 1e-12 (the gradient fit's xtol is 1e-6 on its
Gauss-Newton step), or after 2000 evaluations. grainlearning (the granular
calibration toolbox) is not used: it pins numpy < 2, which would pull jax back.

Also: the loss and its gradient along k_n for the (k_n, gamma_n) restitution fit with
the fit's contact resolution (window edges, dt tied to the contact time) and with
LAMMPS's (sampled edges, fixed dt = 1e-4), figure results/calibrate_smoothness.png.

Run: python experiments/calibrate_impacts.py [--results DIR]
Writes experiments/results/calibrate_impacts.{md,json}, calibrate_*.png and the two
held-out tables calibrate_{hertz,impacts}_table.csv (inputs of the README's examples);
--results: another folder for all of them.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from calibrate import diagnostics as D  # noqa: E402
from calibrate import fitting as F  # noqa: E402
from calibrate.collisions import CollisionModel  # noqa: E402
from calibrate.setup import ImpactSetup  # noqa: E402
from calibrate.plot import plot_result  # noqa: E402
from calibrate.space import ParameterSpace  # noqa: E402
from calibrate.targets import ObliqueImpacts, Restitution  # noqa: E402
from harness import RESULTS, LoadMeter, machine_info, machine_lines, table, write_json, write_text  # noqa: E402

K_N, GAMMA_N = 2e5, 50.0


def gamma_closed(e, k_n=K_N, m_eff=0.5):
    log_e = abs(math.log(e))
    return 2.0 * math.sqrt(k_n / m_eff) * log_e / math.sqrt(log_e ** 2 + math.pi ** 2)


def t_c_closed(k_n, gamma_n, m_eff=0.5):
    return math.pi / math.sqrt(k_n / m_eff - gamma_n ** 2 / 4.0)


def held_out(targets, setup, truth):
    """The table re-measured by the engine at `truth` with other settings."""
    other = ImpactSetup(**{**setup.__dict__, "integrator": "lammps", "contact_edges": "sampled",
                           "steps_per_contact": 1000})
    return CollisionModel(targets, other, truth).simulated(truth)


def cases(results):
    """(name, targets, setup, start material, fitted names, truth, figure stem or None)
    per row of the table."""
    out = []
    e = 0.5
    out.append(("Hooke e_n = 0.5 -> gamma_n", Restitution(v_normal=[1.0], e_n=[e]), ImpactSetup(),
                dict(k_n=K_N, gamma_n=GAMMA_N), ("gamma_n",), dict(gamma_n=gamma_closed(e)), "hooke"))
    k_true, g_true = 5e5, gamma_closed(0.7, 5e5)
    out.append(("Hooke e_n, t_c -> k_n, gamma_n",
                Restitution(v_normal=[1.0], e_n=[0.7], t_c=[t_c_closed(k_true, g_true)]), ImpactSetup(),
                dict(k_n=K_N, gamma_n=GAMMA_N), ("k_n", "gamma_n"), dict(k_n=k_true, gamma_n=g_true), None))
    truth = dict(k_n=3e5, gamma_n=400.0)
    speeds = [0.2, 0.5, 1.0, 2.0, 4.0]
    setup = ImpactSetup(model="hertz_lammps")
    data = held_out(Restitution(v_normal=speeds, e_n=[0.5] * 5), setup, truth)
    t_c = np.array([np.nan, np.nan, data["t_c"][2], np.nan, np.nan])
    t = Restitution(v_normal=speeds, e_n=data["e_n"], t_c=t_c)
    write_table(results, "calibrate_hertz_table.csv", dict(v_normal=np.array(speeds), e_n=data["e_n"], t_c=t_c))
    out.append(("Hertz (LAMMPS) e_n(v), t_c(1) -> k_n, gamma_n", t, setup, dict(k_n=1e5, gamma_n=100.0),
                ("k_n", "gamma_n"), truth, "hertz"))
    angles = [5.0, 15.0, 30.0, 45.0, 60.0, 75.0, 85.0]
    setup = ImpactSetup(wall=True, friction=True)
    truth = dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=2.0 / 7.0, mu=0.3)
    data = held_out(ObliqueImpacts(incidence_deg=angles, rebound_angle_deg=[0.0] * 7), setup, truth)
    t = ObliqueImpacts(incidence_deg=angles, rebound_angle_deg=data["rebound_angle_deg"])
    out.append(("impacts rebound angle -> mu", t, setup, dict(truth, mu=0.5), ("mu",), dict(mu=0.3), "impacts"))
    t = ObliqueImpacts(incidence_deg=angles, rebound_angle_deg=data["rebound_angle_deg"],
                       vt_ratio=data["vt_ratio"], spin_out=data["spin_out"])
    write_table(results, "calibrate_impacts_table.csv", dict(incidence_deg=np.array(angles), **{
        k: data[k] for k in ("rebound_angle_deg", "vt_ratio", "spin_out")}))
    out.append(("impacts angle, v_t ratio, spin -> mu, k_t_ratio", t, setup, dict(truth, mu=0.5, k_t_ratio=0.2),
                ("mu", "k_t_ratio"), dict(mu=0.3, k_t_ratio=2.0 / 7.0), None))
    return out


def write_table(results, name, columns):
    """A target table as CSV in `results` (the README's command examples read them)."""
    path = os.path.join(results, name)
    keys = list(columns)
    with open(path, "w") as f:
        f.write(",".join(keys) + "\n")
        for row in zip(*(columns[k] for k in keys), strict=True):
            f.write(",".join("" if np.isnan(v) else repr(float(v)) for v in row) + "\n")
    return path


def relative_error(values, truth):
    return max(abs(values[k] / v - 1) if values.get(k) is not None else math.inf for k, v in truth.items())


def nelder_mead(model, space, max_evaluations=2000):
    """scipy Nelder-Mead on calibrate.fitting.loss in the same coordinates and start."""
    dtype = model.rows.params.dt.dtype
    x0 = space.init(dtype)
    names = space.fit
    count = [0]

    def f(z):
        count[0] += 1
        x = dict(x0, **{k: jnp.asarray(v, dtype) for k, v in zip(names, z, strict=True)})
        return float(F.loss(x, model.rows, names))

    f(np.array([float(x0[k]) for k in names]))  # compile outside the timing
    count[0] = 0
    t0 = time.perf_counter()
    res = scipy.optimize.minimize(f, np.array([float(x0[k]) for k in names]), method="Nelder-Mead",
                                  options=dict(xatol=1e-6, fatol=1e-12, maxfev=max_evaluations))
    wall = time.perf_counter() - t0
    return dict(values={k: float(np.exp(v)) for k, v in zip(names, res.x, strict=True)}, simulations=count[0],
                iterations=int(res.nit), wall=wall, converged=bool(res.success), loss=float(res.fun))


def run(results):
    meter = LoadMeter()
    rows = []
    for name, targets, setup, start, fit, truth, figure in cases(results):
        space = ParameterSpace(start, fit)
        t0 = time.perf_counter()
        model = CollisionModel(targets, setup, start)
        F.fit(model, space)
        cold_wall = time.perf_counter() - t0  # model setup + compilation + fit
        warm = F.fit(model, space)  # compiled: the cost of the fit itself
        entry = dict(case=name, fit=list(fit), lbfgs=dict(
            iterations=warm.iterations, simulations=warm.simulations, wall=warm.wall_time, cold_wall=cold_wall,
            converged=warm.converged, error=relative_error(warm.fitted, truth), values=warm.fitted,
            identifiable=warm.identifiable))
        if setup.friction is False:
            adam = F.fit(model, space, optimizer="adam", max_iterations=500, learning_rate=0.05)
            entry["adam"] = dict(iterations=adam.iterations, simulations=adam.simulations, wall=adam.wall_time,
                                 converged=adam.converged, error=relative_error(adam.fitted, truth),
                                 values=adam.fitted)
        nm = nelder_mead(model, space)
        entry["nelder_mead"] = dict(nm, error=relative_error(nm["values"], truth))
        if figure:  # fitted curve against the data, loss and gradient along each parameter
            out = dict(warm.to_dict(), curve=D.fitted_curve(model, warm.endpoint),
                       profiles=[D.loss_profile(model, space, warm.endpoint, k) for k in fit])
            entry["figures"] = plot_result(out, os.path.join(results, f"calibrate_{figure}"))
        rows.append(entry)
        print(name, json.dumps(entry), flush=True)
    load = meter.foreign_cores()
    smooth = smoothness()
    return dict(rows=rows, smoothness=smooth, machine=machine_info(), other_load=load)


def smoothness():
    """Loss and gradient along k_n (around the optimum of the (k_n, gamma_n) fit from
    e_n = 0.7 and t_c) with the fit's resolution and with LAMMPS's (fixed dt = 1e-4)."""
    k_true, g_true = 5e5, gamma_closed(0.7, 5e5)
    t = Restitution(v_normal=[1.0], e_n=[0.7], t_c=[t_c_closed(k_true, g_true)])
    truth = dict(k_n=k_true, gamma_n=g_true)
    out = {}
    for label, setup in (("window, dt = t_0/200 (the fit's)", ImpactSetup()),
                         ("sampled, dt = 1e-4 (LAMMPS)", ImpactSetup(contact_edges="sampled", time_step=1e-4))):
        model = CollisionModel(t, setup, truth)
        space = ParameterSpace(truth, ("k_n", "gamma_n"))
        out[label] = D.loss_profile(model, space, truth, "k_n", factor=1.15, points=121)
    return out


def smoothness_figure(smooth, path):
    from jaxdem.app.plot import pyplot
    plt = pyplot()
    fig, ax = plt.subplots(2, 2, figsize=(9, 5.5), sharex=True)
    for b, (label, prof) in enumerate(smooth.items()):
        v = np.asarray(prof["value"])
        ax[0, b].plot(v, prof["loss"], "k.-", ms=2)
        ax[0, b].set(title=label, ylabel="loss", yscale="log")
        ax[1, b].plot(v, prof["grad"], "b-", label="jax.grad")
        ax[1, b].plot(v, prof["fd_grad"], "r:", label="finite differences of the samples")
        ax[1, b].axhline(0.0, color="0.6", lw=0.5)
        ax[1, b].set(xlabel="k_n (mg/d)", ylabel="dL / d ln k_n")
        ax[1, b].legend(fontsize=7)
        for a in ax[:, b]:
            a.axvline(5e5, color="g", ls="--", lw=0.8)
            a.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(res):
    L = ["# Calibration by gradients vs Nelder-Mead (`experiments/calibrate_impacts.py`)", ""]
    L += machine_lines(res["machine"])
    L.append(f"- other processes kept {res['other_load']:.2f} cores busy on average during the run")
    L.append("- float64. simulations: loss or loss+gradient evaluations, each one simulation of every row. "
             "wall: the fit with compiled code (a second identical fit); cold: model setup + compilation + the "
             "first fit, in a process that has imported jaxdem. error: max relative error of the fitted "
             "parameters against the known answer (closed form, or held-out settings)")
    L.append("")
    rows = []
    for r in res["rows"]:
        g, n = r["lbfgs"], r["nelder_mead"]
        adam = r.get("adam")
        adam_txt = (f"{adam['iterations']} / {adam['simulations']}, {adam['error']:.1e}"
                    f"{'' if adam['converged'] else ' (not converged)'}" if adam else "-")
        rows.append([r["case"], ", ".join(r["fit"]), f"{g['iterations']} / {g['simulations']}",
                     f"{g['wall']:.2f} ({g['cold_wall']:.1f})", f"{g['error']:.1e}", adam_txt,
                     f"{n['iterations']} / {n['simulations']}", f"{n['wall']:.2f}",
                     f"{n['error']:.1e}{'' if n['converged'] else ' (stopped at maxfev)'}"])
    L += table(["target", "fitted", "L-BFGS iterations / simulations", "wall s (cold)", "error",
                "Adam iterations / simulations, error", "Nelder-Mead iterations / simulations", "wall s", "error"],
               rows)
    L.append("")
    L.append("Loss and gradient along k_n (e_n = 0.7 and t_c targets, gamma_n at its optimum): "
             "`calibrate_smoothness.png`. With the fit's resolution the loss is smooth and jax's gradient equals "
             "the finite differences of the sampled loss; with LAMMPS's (sampled contact edges at a fixed dt) it "
             "is a sawtooth: " + ", ".join(
                 f"{label}: largest |jax.grad - FD| / max |FD| = {_mismatch(p):.2g}"
                 for label, p in res["smoothness"].items()) + ".")
    return "\n".join(L) + "\n"


def _mismatch(prof):
    g, fd = np.asarray(prof["grad"]), np.asarray(prof["fd_grad"])
    return float(np.max(np.abs(g - fd)[1:-1]) / np.max(np.abs(fd)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--results", default=RESULTS, help="folder for the report, figures and tables")
    args = p.parse_args(argv)
    os.makedirs(args.results, exist_ok=True)
    res = run(args.results)
    smoothness_figure(res["smoothness"], os.path.join(args.results, "calibrate_smoothness.png"))
    write_json(os.path.join(args.results, "calibrate_impacts.json"), res)
    print(write_text(os.path.join(args.results, "calibrate_impacts.md"), report(res)))


if __name__ == "__main__":
    main()
