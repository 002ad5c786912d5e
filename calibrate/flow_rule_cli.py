"""`jaxdem calibrate flow-rule`: friction mu and/or rolling friction mu_roll fitted to
steady chute-flow data (theta, h, mean_vx) by a derivative-free secant fit (`secant`)
through ensembles of chutes (`chutes`), and the normal damping gamma_n beside them from
restitution data (`restitution_rows`, exact rows of the same least squares);
checkpointed every iteration in a run file (`fitfile`) that `--resume` continues. Every
option and the target tables are checked before any simulation."""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

from jaxdem.app.cli import MATERIAL, _material, _material_arguments, _real, _seeds, _whole

# the options a resumed fit takes from the command line; the rest is the run file's
RESUME_OPTIONS = ("--resume", "--json", "--quiet", "--plot", "--devices")
FIT_NAMES = ("mu", "mu_roll", "gamma_n")
FRICTION = ("mu", "mu_roll")  # what the plain forms of --probe, --max-step and --bounds apply to
FRICTION_DEFAULTS = dict(probe=0.1, max_step=0.2, bounds=(0.02, 2.0))
# gamma_n's scale is its start value's: probe 10% of it (the scale at which its flow
# slopes count as measured, `secant.VARIED_FRACTION`), largest step 100% of it; its
# bounds 0 and the largest gamma_n the chutes' dt allows (the dashpot's stability limit)
GAMMA_N_PROBE, GAMMA_N_MAX_STEP = 0.1, 1.0


def add_flow_rule(kinds, formatter):
    f = kinds.add_parser("flow-rule", formatter_class=formatter,
                         help="mu, mu_roll (and gamma_n from restitution data) from steady chute flows: mean "
                              "velocity against tilt and layer thickness",
                         description="Fit the friction coefficient mu, the rolling friction mu_roll (with "
                                     "--rolling sds), or both, to steady chute-flow data (the mean x "
                                     "velocity of layers of thickness h at tilt theta) by a secant fit through "
                                     "ensembles of simulated chutes, warm-started from iteration to iteration; "
                                     "with --restitution, the normal damping gamma_n beside them (its impacts' "
                                     "exact slopes join the same least squares). Derivative-free in the flows: "
                                     "no gradient estimator of steady V has passed its validation yet (README).")
    f.add_argument("--data", default=None, metavar="CSV",
                   help="columns theta_deg, h, mean_vx and optional sigma (degrees, d, d/tau), and optional h_stop "
                        "rows (theta_deg, h_stop alone); required unless --resume")
    f.add_argument("--fit", default="mu", help="fitted coefficients: mu and/or mu_roll (needs --rolling sds), and "
                                                "gamma_n beside them (needs --restitution); the others keep their "
                                                "option's value")
    f.add_argument("--restitution", default=None, metavar="CSV",
                   help="normal impacts of two equal grains (of a grain on a flat wall with --restitution-wall) "
                        "for --fit ...,gamma_n: columns v_normal, e_n and optional t_c, max_overlap, sigma_e_n, "
                        "sigma_t_c, sigma_max_overlap (d/tau, tau, d)")
    f.add_argument("--restitution-wall", action="store_true",
                   help="the --restitution impacts are a grain on a flat wall of the same material (m_eff = m, "
                        "a drop test on a plate; as calibrate restitution --wall)")
    f.add_argument("--init", default=None,
                   help="start values, name=value[,name=value] of fitted names, in the --bounds (default: the "
                        "--mu, --mu-roll, --gamma-n values; mu 0.5, gamma_n 50)")
    f.add_argument("--lx", type=_real(3.5), default=10.0, help="box length along the flow (d), >= 3.5")
    f.add_argument("--ly", type=_real(3.5), default=5.0, help="box width (d), >= 3.5")
    f.add_argument("--base", choices=["rough", "ordered", "smooth"], default="rough", help="chute base")
    f.add_argument("--polydispersity", type=_real(0.0, 0.5, high_open=True), default=0.0,
                   help="diameters uniform in [1-p, 1+p], 0 <= p < 0.5")
    f.add_argument("--seeds", type=_seeds, default=[0, 1],
                   help="pile seeds: every target runs on each; their spread is the prediction's error")
    _material_arguments(f, 2e-4)  # the contact law, --float64, --json
    for action in f._actions:  # parsed (to be refused by name) but not offered: a flow-rule fit needs friction
        if action.dest == "frictionless":
            action.help = argparse.SUPPRESS
    f.add_argument("--force", action="store_true", help="accept dt > t_c/5")
    f.add_argument("--settle-steps", type=_whole(0), default=100_000, help="bound on each pile's settling run")
    f.add_argument("--develop-steps", type=_whole(1), default=200_000,
                   help="first iteration: steps of flow from the settled pile before the averaging")
    f.add_argument("--relax-steps", type=_whole(0), default=50_000,
                   help="later iterations: steps at the new mu before the averaging (the warm start)")
    f.add_argument("--average-steps", type=_whole(1), default=100_000,
                   help="steps averaged for each member's mean_vx, at least 10 --sample-every")
    f.add_argument("--sample-every", type=_whole(1), default=1000, help="steps per series sample")
    f.add_argument("--max-extensions", type=_whole(0), default=0,
                   help="further --average-steps windows a member runs at most while its flow is not steady, "
                        "measured on the last (default 0: none)")
    f.add_argument("--stop-margin", type=_real(0.0, low_open=True), default=3.0,
                   help="h_stop rows: each layer's ramp starts this many degrees above the row's angle and ends as "
                        "many below it, > 0")
    f.add_argument("--stop-rate", type=_real(0.0, low_open=True), default=0.1,
                   help="h_stop rows: the ramp lowers the tilt by this many degrees per tau, > 0 (part of the "
                        "prediction: a faster ramp stops lower)")
    f.add_argument("--probe", default="0.1",
                   help="first step of mu and mu_roll, > 0; or per coefficient name=VALUE[,name=VALUE] (gamma_n: "
                        "default 10%% of its start)")
    f.add_argument("--max-step", default="0.2",
                   help="largest step of mu and mu_roll, > 0; or name=VALUE[,name=VALUE] (gamma_n: default its start)")
    f.add_argument("--bounds", default="0.02,2.0",
                   help="lowest,highest value of mu and mu_roll, 0 <= lowest < highest; or "
                        "name=LOWEST:HIGHEST[,...] (gamma_n: default 0 and the largest the --dt allows)")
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
            raise ValueError(f"--fit {n}: not a coefficient a flow-rule fit takes; fit {', '.join(FIT_NAMES)}")
    if not fit or len(set(fit)) != len(fit):
        raise ValueError(f"--fit: give each of {', '.join(FIT_NAMES)} at most once, got {args.fit!r}")
    if "mu_roll" in fit and args.rolling is None:
        raise ValueError("--fit mu_roll needs rolling resistance: --rolling sds with --k-roll, --gamma-roll")
    if "gamma_n" in fit and args.restitution is None:
        raise ValueError("--fit gamma_n needs restitution data beside the flows: --restitution CSV (v_normal, e_n)")
    if fit == ["gamma_n"]:
        raise ValueError("--fit gamma_n alone: the flows do not fix it; fit it beside mu or mu_roll, or from "
                         "impacts alone with jaxdem calibrate restitution")
    if args.restitution is not None and "gamma_n" not in fit:
        raise ValueError("--restitution is read only to fit gamma_n: add it to --fit (e.g. --fit mu,gamma_n)")
    if args.restitution_wall and args.restitution is None:
        raise ValueError("--restitution-wall says how the --restitution impacts were made: give --restitution CSV")
    return fit


def _start(args, fit, bounds):
    """The start point (name -> value) from --init, else the fitted names' options, each
    in its `bounds` where they are known yet (gamma_n's default bounds come later:
    `_check_dt`)."""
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
        value = given.get(name, MATERIAL.get(name) if option is None else option)
        if value is None:
            raise ValueError(f"--fit {name} needs a start value: --init {name}=VALUE or --{name.replace('_', '-')}")
        if name in bounds:
            _check_start(name, value, bounds[name], name in given)
        start[name] = value
    return start


def _check_start(name, value, bounds, from_init):
    lo, hi = bounds
    if not (math.isfinite(value) and lo <= value <= hi):
        source = f"--init {name}" if from_init else f"--{name.replace('_', '-')} (the start of --fit {name})"
        raise ValueError(f"{source} must be in the --bounds [{lo:g}, {hi:g}], got {value:g}")


def _per_name(args, option, fit, pair):
    """--probe, --max-step (pair False) or --bounds (pair True): a plain value (bounds:
    lowest,highest) for mu and mu_roll, or name=VALUE (name=LOWEST:HIGHEST) entries of
    fitted names. Returns name -> value (bounds: [lowest, highest]) of the names it gives."""
    text = getattr(args, option[2:].replace("-", "_"))
    form = "name=LOWEST:HIGHEST[,name=...]" if pair else "name=VALUE[,name=VALUE]"
    plain = "lowest,highest" if pair else "one number"

    def numbers(parts, where):
        try:
            values = [float(x) for x in parts]
        except ValueError:
            raise ValueError(f"{where} must be {plain if where == option else 'numbers'} (or {form}), "
                             f"got {text!r}") from None
        if pair and not (len(values) == 2 and all(map(math.isfinite, values)) and 0 <= values[0] < values[1]):
            raise ValueError(f"{where} must satisfy 0 <= lowest < highest, got {text!r}")
        if not pair and not (len(values) == 1 and math.isfinite(values[0]) and values[0] > 0):
            raise ValueError(f"{where} must be > 0, got {text!r}")
        return values if pair else values[0]

    if "=" not in text:
        value = numbers(text.split(","), option)
        return {n: value for n in fit if n in FRICTION}
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        name = name.strip()
        if name not in fit or name in out:
            raise ValueError(f"{option} must be {form} of the fitted {', '.join(fit)}, each once, got {text!r}")
        out[name] = numbers(value.split(":") if pair else [value], f"{option} {name}")
    return out


def _step_settings(args, fit):
    """probe, max_step, bounds (name -> value) of the names they are known for before jax
    (gamma_n's defaults are set by `_check_dt`)."""
    out = {}
    for option, key, pair in (("--probe", "probe", False), ("--max-step", "max_step", False),
                              ("--bounds", "bounds", True)):
        given = _per_name(args, option, fit, pair)
        default = FRICTION_DEFAULTS[key]
        out[key] = {n: given.get(n, list(default) if pair else default) for n in fit if n in FRICTION or n in given}
    return out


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
    stepping = _step_settings(args, fit)
    start = _start(args, fit, stepping["bounds"])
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
    targets.check_unique()
    for r, t in enumerate([] if targets.stop_h is None else targets.stop_theta_deg.tolist()):
        if not (0.0 < t - args.stop_margin and t + args.stop_margin < 90.0):
            raise ValueError(f"--stop-margin {args.stop_margin:g}: the ramp of h_stop row {r + 1} (theta_deg = "
                             f"{t:g}) would leave (0, 90) degrees; lower it below {min(t, 90.0 - t):g}")
    restitution = None
    if args.restitution is not None:
        from .targets import Restitution
        restitution = Restitution.from_csv(args.restitution)
    _check_out(args.out, args.overwrite)
    material = dict(_material(args), normal=args.model, force_dt=args.force)
    setup = ChuteSetup(lx=args.lx, ly=args.ly, base=args.base, polydispersity=args.polydispersity,
                       seeds=tuple(args.seeds), material=material, settle_steps=args.settle_steps,
                       develop_steps=args.develop_steps, relax_steps=args.relax_steps,
                       average_steps=args.average_steps, sample_every=args.sample_every,
                       max_extensions=args.max_extensions, stop_margin=args.stop_margin, stop_rate=args.stop_rate)
    settings = dict(fit=fit, start=start, **stepping, memory=len(fit) + 2, max_iterations=args.max_iterations,
                    float64=args.float64, restitution_wall=bool(args.restitution_wall))
    return targets, restitution, setup, settings


def _x64(settings):
    """float64 if the fit asks for it (float32 otherwise, in a process of its own; a
    program calling `main` in-process keeps its jax setting)."""
    if settings["float64"]:
        import jax
        jax.config.update("jax_enable_x64", True)


def _check_dt(args, setup, settings):
    """The time-step check at the start point, and gamma_n's settings: its bounds within
    the largest gamma_n the dt allows (default: 0 to it), its start in them, its probe and
    largest step (defaults from its start) in `settings`."""
    from jaxdem.app.cli import _check_time_step, _largest_gamma_n
    start = settings["start"]
    if "gamma_n" in settings["fit"]:
        top = _largest_gamma_n(args, setup.material_at(start))
        bounds = settings["bounds"].setdefault("gamma_n", [0.0, top])
        if bounds[1] > top:
            raise ValueError(f"--bounds gamma_n: highest {bounds[1]:g} is above {top:.4g}, the largest gamma_n the "
                             f"--dt {args.dt:g} allows (the dashpot's stability limit); lower it or the --dt")
        _check_start("gamma_n", start["gamma_n"], bounds, args.init is not None and "gamma_n=" in args.init)
        if start["gamma_n"] <= 0 and not {"gamma_n"} <= set(settings["probe"]) & set(settings["max_step"]):
            raise ValueError("--fit gamma_n from 0: give its scale, --probe gamma_n=VALUE --max-step gamma_n=VALUE")
        settings["probe"].setdefault("gamma_n", GAMMA_N_PROBE * start["gamma_n"])
        settings["max_step"].setdefault("gamma_n", GAMMA_N_MAX_STEP * start["gamma_n"])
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
        settings, setup, targets, restitution, evaluations, summary, read_model = fitfile.read(args.resume)
        path = args.resume
        _x64(settings)
        if summary is not None:
            print(f"jaxdem calibrate flow-rule: {path} is a finished fit; nothing to resume, the file is left as "
                  "it is (its summary follows)", file=sys.stderr)
            return _report(args, summary, path)
    else:
        targets, restitution, setup, settings = _checks(args)
        evaluations, path = [], args.out
        _use_devices(args, fitfile.member_count(targets.h.tolist(), len(setup.seeds),
                                                None if targets.stop_h is None else targets.stop_h.tolist()))
        _x64(settings)
        _check_dt(args, setup, settings)
    args.interrupt_hint = (f"; {path} keeps every finished iteration: continue with jaxdem calibrate flow-rule "
                           f"--resume {path}")
    from .chutes import ChuteModel, show_point
    from .secant import fit
    say = (lambda text: None) if args.quiet else (lambda text: print(f"calibrate flow-rule: {text}",
                                                                       file=sys.stderr))
    if resumed:
        model = read_model()
        say(f"resuming {path}: {len(evaluations)} iteration(s) done")
    else:
        model = ChuteModel.build(targets, setup, settings["start"], progress=say)
        fitfile.write(path, settings, setup, targets, model, evaluations, restitution=restitution)
    rows = None
    if restitution is not None:
        from .restitution_rows import RestitutionRows
        rows = RestitutionRows(restitution, setup.material, settings["fit"], wall=settings["restitution_wall"])
    step_options = _step_options(settings)

    def progress(k, ev, proposal):
        n_steady = int(ev.steady.sum())
        say(f"iteration {k}: {show_point(ev.point)}  loss {proposal.loss:.4g}  steady {n_steady}/{len(ev.steady)}  "
            f"{ev.wall_time:.0f} s  -> next {show_point(proposal.next_point)} ({proposal.reason})")

    def checkpoint(evs, proposal):
        fitfile.write(path, settings, setup, targets, model, evs, restitution=restitution)

    values, sigma, signs = target_vector(targets)
    evaluations, proposal = fit(model, settings["start"], values, sigma, max_iterations=settings["max_iterations"],
                                history=evaluations, checkpoint=checkpoint, progress=progress, exact=rows,
                                signs=signs, **step_options)
    summary = summarize(targets, model, evaluations, proposal, settings, rows)
    fitfile.write(path, settings, setup, targets, model, evaluations, summary, restitution=restitution)
    return _report(args, summary, path)


def _step_options(settings) -> dict:
    """`secant_step`'s options from the settings (a run file of format 2 holds one probe,
    max_step and bounds for every fitted name)."""
    bounds = settings["bounds"]
    return dict(names=tuple(settings["fit"]), probe=settings["probe"], max_step=settings["max_step"],
                bounds=bounds if isinstance(bounds, dict) else tuple(bounds), memory=settings["memory"])


def target_vector(targets):
    """What the secant fit matches: the flow rows' mean_vx, then the h_stop rows' angles
    (the stop angle their layers must reach); the errors (None, or NaN where not given:
    an h_stop row has none); the signs of the probe direction (+1 flows, -1 stop angles,
    which rise with resistance)."""
    n_stop = 0 if targets.stop_h is None else len(targets.stop_h)
    if not n_stop:
        return targets.mean_vx, targets.sigma, None
    sigma = np.full(targets.n_rows, np.nan) if targets.sigma is None else targets.sigma
    return (np.concatenate([targets.mean_vx, targets.stop_theta_deg]), np.concatenate([sigma, np.full(n_stop, np.nan)]),
            np.concatenate([np.ones(targets.n_rows), -np.ones(n_stop)]))


def summarize(targets, model, evaluations, proposal, settings, rows=None) -> dict:
    """The --json object (keys are a contract): each fitted name's last value and its
    `<name>_history`, and per name `uncertainty` (None unless identifiable) and
    `interval_95` (None unless identifiable and two seeds or more: value -+ t95(dof)
    uncertainty, Student's t with `uncertainty_dof` = seeds - 1 degrees of freedom, the
    piles the error rests on), `identifiable`, `slope`, `slope_error` (None where the
    flows did not measure it);
    with restitution rows `predicted_restitution` (one row per impact); with h_stop rows
    `predicted_h_stop` (one per row: theta_deg, h_stop, theta_stop, sem, stopped, reason)."""
    last = evaluations[-1]
    sigma = targets.sigma
    n = targets.n_rows
    names = settings["fit"]
    predicted = [dict(theta_deg=float(t), h=float(h), mean_vx=float(v), sem=float(e), steady=bool(st),
                      measured=float(m), sigma=None if sigma is None or math.isnan(sigma[r]) else float(sigma[r]),
                      reason=why or None)
                 for r, (t, h, v, e, st, m, why) in enumerate(zip(targets.theta_deg, targets.h, last.mean_vx[:n],
                                                                  last.sem[:n], last.steady[:n], targets.mean_vx,
                                                                  last.reasons[:n]))]
    stops = None
    if targets.stop_h is not None:
        stops = [dict(theta_deg=float(t), h_stop=float(h), theta_stop=float(v), sem=float(e), stopped=bool(st),
                      reason=why or None)
                 for t, h, v, e, st, why in zip(targets.stop_theta_deg, targets.stop_h, last.mean_vx[n:],
                                                last.sem[n:], last.steady[n:], last.reasons[n:])]
    cold = model.total_settle_particle_steps + evaluations[0].particle_steps
    warm = evaluations[1].particle_steps if len(evaluations) > 1 else None
    from jaxdem.analysis.statistics import t95

    from .secant import secant_step
    values, errors, signs = target_vector(targets)
    losses = [secant_step(evaluations[:k + 1], values, errors, signs=signs, **_step_options(settings)).loss
              for k in range(len(evaluations))]
    per_name = lambda d: {n: None if d is None else d[n] for n in names}
    uncertainty = {n: proposal.sigma[n] if proposal.identifiable[n] else None for n in names}
    dof = len(model.setup.seeds) - 1 or None
    half = {n: None if uncertainty[n] is None or dof is None else t95(dof) * uncertainty[n] for n in names}
    interval = {n: None if half[n] is None else [last.point[n] - half[n], last.point[n] + half[n]] for n in names}
    return dict({n: last.point[n] for n in names}, fit=list(names), method="secant", seeds=list(model.setup.seeds),
                iterations=len(evaluations),
                simulations=sum(e.simulations for e in evaluations),
                particle_steps=model.total_settle_particle_steps + sum(e.particle_steps for e in evaluations),
                loss_history=losses, **{f"{n}_history": [e.point[n] for e in evaluations] for n in names},
                predicted=predicted,
                uncertainty=uncertainty, uncertainty_dof=dof, interval_95=interval,
                identifiable=dict(proposal.identifiable), slope=per_name(proposal.slope),
                slope_error=per_name(proposal.slope_error), converged=proposal.converged, reason=proposal.reason,
                warm_start=dict(cold_particle_steps=cold, warm_particle_steps=warm,
                                saved_fraction=None if warm is None else 1.0 - warm / cold),
                wall_time=sum(e.wall_time for e in evaluations), start=settings["start"],
                **({} if rows is None else dict(predicted_restitution=rows.report(last.exact))),
                **({} if stops is None else dict(predicted_h_stop=stops)))


def _report(args, summary, path):
    out = dict(summary, out=os.path.abspath(path))
    if args.plot:
        from .plot import plot_flow_rule
        out["figures"] = plot_flow_rule(summary, os.path.splitext(os.path.abspath(path))[0])
    if args.json:
        print(json.dumps(out))
        return
    k = len(summary["seeds"])
    basis = (f"{k} seeds' piles: {k - 1} degree{'s' * (k > 2)} of freedom" if k > 1 else
             "one seed's piles: their window noise only, the spread between piles not measured")
    for name in summary["fit"]:
        u, band = summary["uncertainty"][name], summary.get("interval_95", {}).get(name)
        print(f"{name} = {summary[name]:.6g}" + (f" +- {u:.2g} (one standard error; {basis})" if u is not None
                                                 else " (no error: not identifiable)")
              + ("" if band is None else f"; 95% interval {band[0]:.3g} to {band[1]:.3g} (Student's t)"))
    print(f"{'converged' if summary['converged'] else 'NOT converged'}: {summary['reason']}")
    n = summary["iterations"]
    print(f"{n} iteration{'' if n == 1 else 's'}, {summary['simulations']} simulations, "
          f"{summary['particle_steps']:.3g} particle-steps, {summary['wall_time']:.0f} s")
    for row in summary["predicted"]:
        print(f"  theta {row['theta_deg']:g} deg, h {row['h']:g} d: mean_vx {row['mean_vx']:.4g} +- {row['sem']:.2g} "
              f"(data {row['measured']:.4g}){'' if row['steady'] else '  not steady: ' + row['reason']}")
    for row in summary.get("predicted_h_stop", []):
        print(f"  h_stop {row['h_stop']:g} d: stops at theta {row['theta_stop']:.4g} +- {row['sem']:.2g} deg (data "
              f"{row['theta_deg']:g}){'' if row['stopped'] else '  no stop angle: ' + row['reason']}")
    for row in summary.get("predicted_restitution", []):
        measured = [(k, row[k], row[f"{k}_measured"]) for k in ("e_n", "t_c", "max_overlap") if k in row]
        print(f"  impact at v_normal {row['v_normal']:g} d/tau: " + ", ".join(
            f"{k} {p:.4g}" + ("" if m is None else f" (data {m:.4g})") for k, p, m in measured))
    print(f"wrote {', '.join([out['out']] + out.get('figures', []))}")
