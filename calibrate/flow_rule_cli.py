"""`jaxdem calibrate flow-rule`: friction mu and/or rolling friction mu_roll fitted to
steady chute-flow data (theta, h, mean_vx) by a derivative-free secant fit (`secant`)
through ensembles of chutes (`chutes`), checkpointed every iteration in a run file (`fitfile`) that `--resume`
continues. Every option and the target table are checked before any simulation."""
from __future__ import annotations

import json
import math
import os
import sys

from jaxdem.app.cli import _material, _material_arguments, _real, _seeds, _whole

# the options a resumed fit takes from the command line; the rest is the run file's
RESUME_OPTIONS = ("--resume", "--json", "--quiet", "--plot", "--devices")
FIT_NAMES = ("mu", "mu_roll")
NOT_YET = {"gamma_n": "gamma_n needs restitution targets beside the flows (calibrate restitution fits it alone)"}


def add_flow_rule(kinds, formatter):
    f = kinds.add_parser("flow-rule", formatter_class=formatter,
                         help="mu, mu_roll from steady chute flows: mean velocity against tilt and layer thickness",
                         description="Fit the friction coefficient mu, the rolling friction mu_roll (with "
                                     "--rolling sds), or both, to steady chute-flow data (the mean x "
                                     "velocity of layers of thickness h at tilt theta) by a secant fit through "
                                     "ensembles of simulated chutes, warm-started from iteration to iteration. "
                                     "Derivative-free: no gradient estimator of steady V has passed its "
                                     "validation yet (README).")
    f.add_argument("--data", default=None, metavar="CSV",
                   help="columns theta_deg, h, mean_vx and optional sigma (degrees, d, d/tau); required unless "
                        "--resume")
    f.add_argument("--fit", default="mu", help="fitted coefficients: mu, mu_roll (needs --rolling sds) or mu,mu_roll; "
                                                "the others keep their option's value")
    f.add_argument("--init", default=None,
                   help="start values, name=value[,name=value] of fitted names, in the --bounds (default: the "
                        "--mu, --mu-roll values; mu 0.5)")
    f.add_argument("--lx", type=_real(3.5), default=10.0, help="box length along the flow (d), >= 3.5")
    f.add_argument("--ly", type=_real(3.5), default=5.0, help="box width (d), >= 3.5")
    f.add_argument("--base", choices=["rough", "ordered", "smooth"], default="rough", help="chute base")
    f.add_argument("--polydispersity", type=_real(0.0, 0.5, high_open=True), default=0.0,
                   help="diameters uniform in [1-p, 1+p], 0 <= p < 0.5")
    f.add_argument("--seeds", type=_seeds, default=[0, 1],
                   help="pile seeds: every target runs on each; their spread is the prediction's error")
    _material_arguments(f, 2e-4)  # the contact law, --float64, --json
    f.add_argument("--force", action="store_true", help="accept dt > t_c/5")
    f.add_argument("--settle-steps", type=_whole(0), default=100_000, help="bound on each pile's settling run")
    f.add_argument("--develop-steps", type=_whole(1), default=200_000,
                   help="first iteration: steps of flow from the settled pile before the averaging")
    f.add_argument("--relax-steps", type=_whole(0), default=50_000,
                   help="later iterations: steps at the new mu before the averaging (the warm start)")
    f.add_argument("--average-steps", type=_whole(1), default=100_000,
                   help="steps averaged for each member's mean_vx, at least 10 --sample-every")
    f.add_argument("--sample-every", type=_whole(1), default=1000, help="steps per series sample")
    f.add_argument("--probe", type=_real(0.0, low_open=True), default=0.1,
                   help="first step of each fitted coefficient, > 0")
    f.add_argument("--max-step", type=_real(0.0, low_open=True), default=0.2,
                   help="largest step of any fitted coefficient, > 0")
    f.add_argument("--bounds", default="0.02,2.0",
                   help="lowest,highest value of every fitted coefficient, 0 <= lowest < highest")
    f.add_argument("--max-iterations", type=_whole(1), default=8, help="evaluations of the ensemble, >= 1")
    f.add_argument("--devices", type=_whole(1), default=None,
                   help="XLA CPU devices the members run on (default: one per core, at most one per member)")
    f.add_argument("--out", default="flow_rule_fit.h5", help="run file, rewritten after every iteration")
    f.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    f.add_argument("--resume", default=None, metavar="FILE",
                   help="continue an interrupted fit with FILE's settings (only --json, --quiet, --plot, "
                        "--devices apply)")
    f.add_argument("--plot", action="store_true", help="write PNG figures beside the run file")
    f.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    f.set_defaults(func=_flow_rule)


# ---------------------------------------------------------------- checks (before any work)
def _options_given(argv):
    """The flow-rule options argv gives explicitly (whatever their values)."""
    import argparse

    from jaxdem.app.cli import build_parser
    parser = build_parser()
    calibrate = parser.commands["calibrate"]
    kinds = next(a for a in calibrate._actions if isinstance(a, argparse._SubParsersAction))
    sub = kinds.choices["flow-rule"]
    marker = object()
    flags = {a.dest: a.option_strings[0] for a in sub._actions if a.option_strings and a.dest != "help"}
    sub.set_defaults(**{dest: marker for dest in flags})
    given = parser.parse_args(argv)
    return [flag for dest, flag in flags.items() if getattr(given, dest, marker) is not marker]


def _fitted(args):
    """The fitted names of --fit, in its order (checked)."""
    fit = [n.strip() for n in args.fit.split(",") if n.strip()]
    for n in fit:
        if n not in FIT_NAMES:
            why = NOT_YET.get(n) or "not a coefficient a flow-rule fit takes"
            raise ValueError(f"--fit {n}: {why}; fit {', '.join(FIT_NAMES)}")
    if not fit or len(set(fit)) != len(fit):
        raise ValueError(f"--fit: give each of {', '.join(FIT_NAMES)} at most once, got {args.fit!r}")
    if "mu_roll" in fit and args.rolling is None:
        raise ValueError("--fit mu_roll needs rolling resistance: --rolling sds with --k-roll, --gamma-roll")
    return fit


def _start(args, fit):
    """The start point (name -> value) from --init, else the fitted names' options."""
    lo, hi = _bounds(args)
    given = {}
    for item in [] if args.init is None else args.init.split(","):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in fit or not value or name in given:
            raise ValueError(f"--init must be name=VALUE[,name=VALUE] of the fitted {', '.join(fit)}, each once, "
                             f"got {args.init!r}")
        try:
            given[name] = float(value)
        except ValueError:
            raise ValueError(f"--init {name}: {value!r} is not a number") from None
    start = {}
    for name in fit:
        option = getattr(args, name)
        value = given.get(name, 0.5 if name == "mu" and option is None else option)
        if value is None:
            raise ValueError(f"--fit {name} needs a start value: --init {name}=VALUE or --{name.replace('_', '-')}")
        if not (math.isfinite(value) and lo <= value <= hi):
            source = f"--init {name}" if name in given else f"--{name.replace('_', '-')} (the start of --fit {name})"
            raise ValueError(f"{source} must be in the --bounds [{lo:g}, {hi:g}], got {value:g}")
        start[name] = value
    return start


def _bounds(args):
    try:
        lo, hi = (float(x) for x in args.bounds.split(","))
    except ValueError:
        raise ValueError(f"--bounds must be lowest,highest (two numbers), got {args.bounds!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
        raise ValueError(f"--bounds must satisfy 0 <= lowest < highest, got {args.bounds!r}")
    return lo, hi


def _checks(args):
    """Everything of a new fit but the time-step check (`_check_dt`: it computes with jax,
    which must come after the device split), before any simulation. Returns (targets,
    setup, settings)."""
    from jaxdem.app.cli import _check_out

    from .setup import ChuteSetup
    from .targets import FlowRuleTargets
    if args.data is None:
        raise ValueError("--data CSV is required (or --resume FILE)")
    if args.frictionless:
        raise ValueError("--frictionless: a flow-rule fit needs friction (it fits mu or mu_roll on rotating grains)")
    fit = _fitted(args)
    lo, hi = _bounds(args)
    start = _start(args, fit)
    if "mu_roll" in start and args.mu_roll is None:
        args.mu_roll = start["mu_roll"]  # the fitted value rules; --rolling sds needs one
    for option, steps in (("--develop-steps", args.develop_steps), ("--relax-steps", args.relax_steps),
                          ("--average-steps", args.average_steps)):
        if steps % args.sample_every:
            raise ValueError(f"{option} ({steps}) must be a multiple of --sample-every ({args.sample_every})")
    if args.average_steps < 10 * args.sample_every:
        raise ValueError(f"--average-steps ({args.average_steps}) must be at least 10 --sample-every "
                         f"({10 * args.sample_every}): a mean's error needs 10 samples")
    targets = FlowRuleTargets.from_csv(args.data)
    if targets.stop_h is not None:
        raise ValueError(f"{args.data}: {len(targets.stop_h)} h_stop row(s): a flow-rule fit predicts the mean "
                         "velocity of flowing layers only, h_stop is not fitted yet (remove those rows)")
    targets.check_unique()
    _check_out(args.out, args.overwrite)
    material = dict(_material(args), normal=args.model, force_dt=args.force)
    setup = ChuteSetup(lx=args.lx, ly=args.ly, base=args.base, polydispersity=args.polydispersity,
                       seeds=tuple(args.seeds), material=material, settle_steps=args.settle_steps,
                       develop_steps=args.develop_steps, relax_steps=args.relax_steps,
                       average_steps=args.average_steps, sample_every=args.sample_every)
    settings = dict(fit=fit, start=start, bounds=[lo, hi], probe=args.probe, max_step=args.max_step,
                    memory=len(fit) + 2, max_iterations=args.max_iterations, float64=args.float64)
    return targets, setup, settings


def _x64(settings):
    """float64 if the fit asks for it (float32 otherwise, in a process of its own; a
    program calling `main` in-process keeps its jax setting)."""
    if settings["float64"]:
        import jax
        jax.config.update("jax_enable_x64", True)


def _check_dt(args, setup, start):
    from jaxdem.app.cli import _check_time_step
    _check_time_step(args, setup.material_at(start))


# ---------------------------------------------------------------- the job
def _flow_rule(args):
    args.command = "calibrate flow-rule"  # (main's error and interruption lines name it)
    from jaxdem.app.cli import _use_devices
    from . import fitfile
    resumed = args.resume is not None
    if resumed:
        if getattr(args, "argv", None) is not None:
            cannot = [o for o in _options_given(args.argv) if o not in RESUME_OPTIONS]
            if cannot:
                raise ValueError(f"--resume continues {args.resume} with the settings stored in it: "
                                 f"{', '.join(cannot)} cannot apply (drop {'it' if len(cannot) == 1 else 'them'}, "
                                 f"or start a new fit without --resume); only {', '.join(RESUME_OPTIONS[1:])} apply")
        _use_devices(args, fitfile.stored_member_count(args.resume))
        settings, setup, targets, evaluations, summary, read_model = fitfile.read(args.resume)
        path = args.resume
        _x64(settings)
        if summary is not None:
            print(f"jaxdem calibrate flow-rule: {path} is a finished fit; nothing to resume, the file is left as "
                  "it is (its summary follows)", file=sys.stderr)
            return _report(args, summary, path)
    else:
        targets, setup, settings = _checks(args)
        evaluations, path = [], args.out
        _use_devices(args, fitfile.member_count(targets.h.tolist(), len(setup.seeds)))
        _x64(settings)
        _check_dt(args, setup, settings["start"])
    args.interrupt_hint = (f"; {path} keeps every finished iteration: continue with jaxdem calibrate flow-rule "
                           f"--resume {path}")
    from .chutes import ChuteModel
    from .secant import fit
    say = (lambda text: None) if args.quiet else (lambda text: print(f"calibrate flow-rule: {text}",
                                                                       file=sys.stderr))
    if resumed:
        model = read_model()
        say(f"resuming {path}: {len(evaluations)} iteration(s) done")
    else:
        model = ChuteModel.build(targets, setup, settings["start"], progress=say)
        fitfile.write(path, settings, setup, targets, model, evaluations)
    step_options = _step_options(settings)

    def progress(k, ev, proposal):
        n_steady = int(ev.steady.sum())
        say(f"iteration {k}: {_point(ev.point)}  loss {proposal.loss:.4g}  steady {n_steady}/{len(ev.steady)}  "
            f"{ev.wall_time:.0f} s  -> next {_point(proposal.next_point)} ({proposal.reason})")

    def checkpoint(evs, proposal):
        fitfile.write(path, settings, setup, targets, model, evs)

    evaluations, proposal = fit(model, settings["start"], targets.mean_vx, targets.sigma,
                                   max_iterations=settings["max_iterations"], history=evaluations,
                                   checkpoint=checkpoint, progress=progress, **step_options)
    summary = summarize(targets, model, evaluations, proposal, settings)
    fitfile.write(path, settings, setup, targets, model, evaluations, summary)
    return _report(args, summary, path)


def _step_options(settings) -> dict:
    return dict(names=tuple(settings["fit"]), probe=settings["probe"], max_step=settings["max_step"],
                bounds=tuple(settings["bounds"]), memory=settings["memory"])


def _point(point) -> str:
    return ", ".join(f"{k} = {v:.6g}" for k, v in point.items())


def summarize(targets, model, evaluations, proposal, settings) -> dict:
    """The --json object (keys are a contract): each fitted name's last value and its
    `<name>_history`, and per name `uncertainty` (None unless identifiable),
    `identifiable`, `slope`, `slope_error`."""
    last = evaluations[-1]
    sigma = targets.sigma
    names = settings["fit"]
    predicted = [dict(theta_deg=float(t), h=float(h), mean_vx=float(v), sem=float(e), steady=bool(st),
                      measured=float(m), sigma=None if sigma is None or math.isnan(sigma[r]) else float(sigma[r]),
                      reason=why or None)
                 for r, (t, h, v, e, st, m, why) in enumerate(zip(targets.theta_deg, targets.h, last.mean_vx,
                                                                  last.sem, last.steady, targets.mean_vx,
                                                                  last.reasons))]
    cold = model.settle_particle_steps + evaluations[0].particle_steps
    warm = evaluations[1].particle_steps if len(evaluations) > 1 else None
    from .secant import secant_step
    losses = [secant_step(evaluations[:k + 1], targets.mean_vx, sigma, **_step_options(settings)).loss
              for k in range(len(evaluations))]
    per_name = lambda d: {n: None if d is None else d[n] for n in names}
    return dict({n: last.point[n] for n in names}, fit=list(names), method="secant", iterations=len(evaluations),
                simulations=sum(e.simulations for e in evaluations),
                particle_steps=model.settle_particle_steps + sum(e.particle_steps for e in evaluations),
                loss_history=losses, **{f"{n}_history": [e.point[n] for e in evaluations] for n in names},
                predicted=predicted,
                uncertainty={n: proposal.sigma[n] if proposal.identifiable[n] else None for n in names},
                identifiable=dict(proposal.identifiable), slope=per_name(proposal.slope),
                slope_error=per_name(proposal.slope_error), converged=proposal.converged, reason=proposal.reason,
                warm_start=dict(cold_particle_steps=cold, warm_particle_steps=warm,
                                saved_fraction=None if warm is None else 1.0 - warm / cold),
                wall_time=sum(e.wall_time for e in evaluations), start=settings["start"])


def _report(args, summary, path):
    out = dict(summary, out=os.path.abspath(path))
    if args.plot:
        from .plot import plot_flow_rule
        out["figures"] = plot_flow_rule(summary, os.path.splitext(os.path.abspath(path))[0])
    if args.json:
        print(json.dumps(out))
        return
    for name in summary["fit"]:
        u = summary["uncertainty"][name]
        print(f"{name} = {summary[name]:.6g}" + (f" +- {u:.2g}" if u is not None else " (no error: not identifiable)"))
    print(f"{'converged' if summary['converged'] else 'NOT converged'}: {summary['reason']}")
    n = summary["iterations"]
    print(f"{n} iteration{'' if n == 1 else 's'}, {summary['simulations']} simulations, "
          f"{summary['particle_steps']:.3g} particle-steps, {summary['wall_time']:.0f} s")
    for row in summary["predicted"]:
        print(f"  theta {row['theta_deg']:g} deg, h {row['h']:g} d: mean_vx {row['mean_vx']:.4g} +- {row['sem']:.2g} "
              f"(data {row['measured']:.4g}){'' if row['steady'] else '  not steady: ' + row['reason']}")
    print(f"wrote {', '.join([out['out']] + out.get('figures', []))}")
