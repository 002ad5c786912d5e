"""`jaxdem calibrate restitution|impacts|flow-rule`: fits from the command line (registered with
the `jaxdem` command through the `jaxdem.commands` entry point; the library does not
import this package). Every value is checked before any simulation; `--json` prints
one JSON object as the last line (keys are a contract)."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

PARAMETER_OPTIONS = {"k_n": "--k-n", "gamma_n": "--gamma-n", "k_t_ratio": "--k-t-ratio", "mu": "--mu",
                     "gamma_t": "--gamma-t"}


def add_commands(subparsers):
    """Adds `calibrate` with its two target kinds to the `jaxdem` parser."""
    c = subparsers.add_parser("calibrate", help="fit contact parameters to collision data by gradients",
                              description="Fit contact parameters to restitution or oblique-impact data by "
                                          "gradients through the engine's collisions (optax).")
    kinds = c.add_subparsers(dest="kind", required=True)
    formatter = argparse.ArgumentDefaultsHelpFormatter

    r = kinds.add_parser("restitution", formatter_class=formatter,
                         help="gamma_n (and k_n) from normal restitution, contact time, peak overlap")
    r.add_argument("--target-e", type=float, nargs="+", default=None, metavar="E",
                   help="measured e_n, one per --v-normal speed, in (0, 1]")
    r.add_argument("--v-normal", type=float, nargs="+", default=[1.0], metavar="V",
                   help="impact speeds (d/tau), > 0")
    r.add_argument("--target-tc", type=float, nargs="+", default=None, metavar="T",
                   help="measured contact times (tau), one per speed, > 0")
    r.add_argument("--target-overlap", type=float, nargs="+", default=None, metavar="D",
                   help="measured peak overlaps (d), one per speed, > 0")
    r.add_argument("--data", default=None, metavar="CSV",
                   help="table instead of the --target options: columns v_normal, e_n, and optional t_c, "
                        "max_overlap, sigma_e_n, sigma_t_c, sigma_max_overlap")
    r.add_argument("--fit", default=None, help="comma list of fitted parameters (default: gamma_n, and k_n "
                                              "when contact times or overlaps are given)")
    _material(r, friction=False)
    _common(r)
    r.set_defaults(func=_restitution)

    i = kinds.add_parser("impacts", formatter_class=formatter,
                         help="mu (and k_t_ratio) from oblique impacts: rebound angle against incidence")
    i.add_argument("--data", required=True, metavar="CSV",
                   help="columns incidence_deg, rebound_angle_deg, and optional vt_ratio, spin_out, speed, "
                        "sigma, sigma_vt_ratio, sigma_spin_out")
    i.add_argument("--fit", default="mu", help="comma list of fitted parameters (mu, k_t_ratio, gamma_t, "
                                               "k_n, gamma_n)")
    i.add_argument("--speed", type=float, default=1.0, help="impact speed of rows without one (d/tau), > 0")
    _material(i, friction=True)
    _common(i)
    i.set_defaults(func=_impacts)

    from .flow_rule_cli import add_flow_rule
    add_flow_rule(kinds, formatter)


def _material(p, friction):
    p.add_argument("--model", choices=["hooke", "hertz", "hertz_lammps"], default="hooke", help="normal law")
    p.add_argument("--k-n", type=float, default=2e5, help="normal stiffness (mg/d), > 0: start value, or fixed")
    p.add_argument("--gamma-n", type=float, default=50.0, help="normal damping (1/tau), >= 0: start or fixed")
    if friction:
        p.add_argument("--mu", type=float, default=0.5, help="friction coefficient, >= 0: start or fixed")
        p.add_argument("--k-t-ratio", type=float, default=2.0 / 7.0, help="k_t / k_n, >= 0: start or fixed")
        p.add_argument("--gamma-t", type=float, default=0.0,
                       help="tangential damping (1/tau), >= 0 (> 0 or fitted: the tangential dashpot exists)")
    p.add_argument("--wall", action="store_true", help="sphere on a flat wall instead of two equal spheres")
    p.add_argument("--limit-damping", action="store_true", help="clamp F_n >= 0")


def _common(p):
    p.add_argument("--optimizer", choices=["lbfgs", "adam"], default="lbfgs")
    p.add_argument("--max-iterations", type=int, default=50, help="per local fit, >= 1")
    p.add_argument("--xtol", type=float, default=1e-6, help="relative tolerance of the Gauss-Newton step, > 0")
    p.add_argument("--steps-per-contact", type=int, default=200, help="time steps per contact time, >= 20")
    p.add_argument("--no-presearch", action="store_true", help="start from the given values only")
    precision = p.add_mutually_exclusive_group()
    precision.add_argument("--float64", action="store_true", help="double precision (the default)")
    precision.add_argument("--float32", action="store_true",
                           help="single precision: faster, e_n only to ~1e-4 (fitted gamma_n to ~1e-3)")
    p.add_argument("--out", default=None, metavar="FILE", help="save the fit result as JSON (jaxdem plot FILE)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument("--plot", action="store_true", help="write PNG figures (next to --out, else in the "
                                                      "current directory)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")


# ---------------------------------------------------------------- checks (before any work)
def _check(option, values, low=None, high=None, low_open=True, high_open=False):
    for v in values if isinstance(values, list) else [values]:
        bad = not math.isfinite(v)
        if low is not None:
            bad |= v <= low if low_open else v < low
        if high is not None:
            bad |= v >= high if high_open else v > high
        if bad:
            lo = "" if low is None else f"{low:g} {'<' if low_open else '<='} "
            hi = "" if high is None else f" {'<' if high_open else '<='} {high:g}"
            raise ValueError(f"{option} must satisfy {lo}{option}{hi}, got {v:g}")


def _check_common(args):
    if args.max_iterations < 1:
        raise ValueError(f"--max-iterations must be >= 1, got {args.max_iterations}")
    _check("--xtol", args.xtol, 0.0)
    if args.steps_per_contact < 20:
        raise ValueError(f"--steps-per-contact must be >= 20, got {args.steps_per_contact}")
    _check("--k-n", args.k_n, 0.0)
    _check("--gamma-n", args.gamma_n, 0.0, low_open=False)
    for name in ("mu", "k_t_ratio", "gamma_t"):
        if hasattr(args, name):
            _check(PARAMETER_OPTIONS[name], getattr(args, name), 0.0, low_open=False)
    if args.out is not None:
        folder = os.path.dirname(os.path.abspath(args.out))
        if not os.path.isdir(folder):
            raise ValueError(f"--out: directory {folder} does not exist")
        if os.path.exists(args.out) and not args.overwrite:
            raise ValueError(f"--out: {args.out} exists (pass --overwrite to replace it)")


def _fit_names(args, names):
    fit = [n.strip() for n in args.fit.split(",") if n.strip()]
    for n in fit:
        if n not in names:
            raise ValueError(f"--fit: unknown parameter {n!r} for this setup (choose from {', '.join(names)})")
    if not fit or len(set(fit)) != len(fit):
        raise ValueError(f"--fit: give each fitted parameter once, got {args.fit!r}")
    return tuple(fit)


def _per_speed(option, values, n):
    if values is not None and len(values) != n:
        raise ValueError(f"{option}: {len(values)} value(s) for {n} --v-normal speed(s); give one per speed")
    return values


# ---------------------------------------------------------------- jobs
def _restitution(args):
    _check_common(args)
    from .setup import ImpactSetup, material_names
    if args.data is None:
        if args.target_e is None:
            raise ValueError("give --target-e (with --v-normal) or --data")
        _check("--target-e", args.target_e, 0.0, 1.0)
        _check("--v-normal", args.v_normal, 0.0)
        if len(args.target_e) != len(args.v_normal):
            raise ValueError(f"--v-normal: {len(args.v_normal)} speed(s) for {len(args.target_e)} --target-e "
                             "values; give one speed per target")
        tc = _per_speed("--target-tc", args.target_tc, len(args.v_normal))
        overlap = _per_speed("--target-overlap", args.target_overlap, len(args.v_normal))
        for option, values in (("--target-tc", tc), ("--target-overlap", overlap)):
            if values is not None:
                _check(option, values, 0.0)
    elif args.target_e is not None or args.target_tc is not None or args.target_overlap is not None:
        raise ValueError("--data replaces --target-e/--target-tc/--target-overlap: give one or the other")
    setup = ImpactSetup(model=args.model, wall=args.wall, limit_damping=args.limit_damping,
                        steps_per_contact=args.steps_per_contact)
    names = material_names(setup)
    fit = _fit_names(args, names) if args.fit else None
    from .targets import Restitution
    if args.data is not None:
        targets = Restitution.from_csv(args.data)
    else:
        targets = Restitution(v_normal=args.v_normal, e_n=args.target_e, t_c=tc, max_overlap=overlap,
                              source="command line")
    if fit is None:
        has_time = any(getattr(targets, k) is not None and not all(map(math.isnan, getattr(targets, k)))
                       for k in ("t_c", "max_overlap"))
        fit = ("k_n", "gamma_n") if has_time else ("gamma_n",)
    start = dict(k_n=args.k_n, gamma_n=args.gamma_n)
    _precision(args)
    return _run(args, targets, setup, start, fit)


def _impacts(args):
    _check_common(args)
    _check("--speed", args.speed, 0.0)
    from .setup import ImpactSetup, material_names
    fit_raw = [n.strip() for n in args.fit.split(",")]
    damping = args.gamma_t > 0 or "gamma_t" in fit_raw
    setup = ImpactSetup(model=args.model, wall=args.wall, friction=True, tangential_damping=damping,
                        limit_damping=args.limit_damping, speed=args.speed, steps_per_contact=args.steps_per_contact)
    fit = _fit_names(args, material_names(setup))
    from .targets import ObliqueImpacts
    targets = ObliqueImpacts.from_csv(args.data)
    start = dict(k_n=args.k_n, gamma_n=args.gamma_n, k_t_ratio=args.k_t_ratio, mu=args.mu)
    if damping:
        start["gamma_t"] = args.gamma_t
    _precision(args)
    return _run(args, targets, setup, start, fit)


def _precision(args):
    """float64 unless --float32; set before the engine makes any array."""
    import jax
    jax.config.update("jax_enable_x64", not args.float32)


def _run(args, targets, setup, start, fit):
    from . import diagnostics as D
    from .collisions import CollisionModel
    from .fitting import fit as run_fit
    from .plot import FORMAT, plot_result
    from .space import ParameterSpace
    space = ParameterSpace(start, fit)
    model = CollisionModel(targets, setup, start)

    def progress(iteration, loss, material):
        if not args.quiet:
            values = "  ".join(f"{k} = {material[k]:.7g}" for k in fit)
            print(f"calibrate {args.kind}: iteration {iteration:3d}  loss {loss:.6e}  {values}", file=sys.stderr)

    res = run_fit(model, space, optimizer=args.optimizer, max_iterations=args.max_iterations, xtol=args.xtol,
                  presearch=not args.no_presearch, progress=progress)
    out = res.to_dict()
    out["format"] = FORMAT
    out["curve"] = D.fitted_curve(model, res.endpoint)
    if args.plot:
        out["profiles"] = [D.loss_profile(model, space, res.endpoint, name) for name in fit]
    summary = _summary(res, out)
    if args.out is not None:
        with open(args.out, "w") as f:
            json.dump(out, f)
        summary["out"] = os.path.abspath(args.out)
    if args.plot:  # paths absolute, as every path in jaxdem's JSON
        stem = os.path.abspath(os.path.splitext(args.out)[0] if args.out else f"calibrate_{args.kind}")
        summary["figures"] = plot_result(out, stem)
    if args.json:
        print(json.dumps(summary))
    else:
        _print(res, summary)


def _summary(res, out):
    """The --json object: every material parameter (fitted ones None when not
    identifiable), the simulated observables at the fit (a number for one row, a list
    for several), and the fit's record."""
    summary = {k: (out["fitted"][k] if k in res.fit else v) for k, v in out["endpoint"].items()}
    n_rows = len(next(iter(out["predicted"].values())))
    if res.kind == "restitution":
        for k, v in out["predicted"].items():
            summary[k] = v[0] if n_rows == 1 else v
    cond = out["conditions"]
    summary["predicted"] = [{**{c: cond[c][i] for c in cond}, **{k: v[i] for k, v in out["predicted"].items()}}
                            for i in range(n_rows)]
    summary["measured"] = [{k: v[i] for k, v in out["measured"].items()} for i in range(n_rows)]
    for key in ("fit", "iterations", "simulations", "loss_history", "converged", "reason", "uncertainty",
                "uncertainty_basis", "identifiable", "wall_time", "optimizer", "local_minima"):
        summary[key] = out[key]
    return summary


def _print(res, summary):
    for k in res.fit:
        v, u = res.fitted[k], res.uncertainty[k]
        if v is None:
            print(f"{k}: not identifiable from these data (std of ln {k} = {res.log_std[k]:.3g})")
        else:
            print(f"{k} = {v:.7g}" + (f" +- {u:.3g}" if u is not None else ""))
    print(f"{'converged' if res.converged else 'NOT converged'}: {res.reason}; {res.iterations} iterations, "
          f"{res.simulations} simulations, {res.wall_time:.1f} s")
    for row, meas in zip(summary["predicted"], summary["measured"]):
        print("  " + "  ".join(f"{k} {row[k]:.6g}" + (f" (data {meas[k]:.6g})" if meas.get(k) is not None else "")
                               for k in meas))
    written = ([summary["out"]] if "out" in summary else []) + summary.get("figures", [])
    if written:
        print(f"wrote {', '.join(written)}")
