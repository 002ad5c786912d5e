"""The `jaxdem` command line. Every job is a subcommand; `--json` makes the last line of
output one JSON object (key names are stable: scripts depend on them; paths in it are
absolute).

Bad input never runs: every option is parsed against its stated range (argparse
`type` functions, so `--help`, a bad value and a misspelt option cost no engine
import), the cross-option and file checks follow, then the time-step check (it imports
jax, not the chute engine), and only then is the engine imported and the job run.
Errors are one line naming the option, exit status 2; warnings are one line each.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import json
import math
import os
import re
import sys
import warnings

from .. import __version__

# ---------------------------------------------------------------- option values


def _range_text(low, high, low_open, high_open):
    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {low:g}"
    return f"{'<' if high_open else '<='} {high:g}" if high is not None else "a finite number"


def _real(low=None, high=None, low_open=False, high_open=False):
    """argparse type: a finite number in the stated range (the message states it)."""
    domain = _range_text(low, high, low_open, high_open)

    def parse(text):
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number {domain}, got {text!r}") from None
        if (not math.isfinite(x) or (low is not None and (x <= low if low_open else x < low))
                or (high is not None and (x >= high if high_open else x > high))):
            raise argparse.ArgumentTypeError(f"must be {domain}, got {text}")
        return x
    return parse


def _whole(low=0):
    """argparse type: a whole number >= low (also written 2e5 or 200_000)."""
    def parse(text):
        try:
            x = int(text)
        except ValueError:
            try:
                f = float(text)
            except ValueError:
                f = float("nan")
            if not (math.isfinite(f) and f.is_integer()):
                raise argparse.ArgumentTypeError(f"must be a whole number >= {low}, got {text!r}") from None
            x = int(f)
        if x < low:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {low}, got {text}")
        return x
    return parse


def _angles(text):
    """argparse type of `sweep --theta`: 'start:stop:count' (evenly spaced) or 'a,b,c'."""
    form = "must be start:stop:count or a comma list of angles in [0, 90) degrees"
    parts = text.split(":")
    if len(parts) not in (1, 3):
        raise argparse.ArgumentTypeError(f"{form}, got {text!r}")
    values = parts[:2] if len(parts) == 3 else text.split(",")
    angles = []
    for v in values:
        try:
            angles.append(float(v))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{form}: {v!r} is not a number") from None
        if not 0.0 <= angles[-1] < 90.0:  # NaN fails too
            raise argparse.ArgumentTypeError(f"{form}: {v} is not in [0, 90)")
    if len(parts) == 1:
        return angles
    if not re.fullmatch(r"\d+", parts[2].strip()) or int(parts[2]) < 1:
        raise argparse.ArgumentTypeError(f"{form}: count {parts[2]!r} is not a whole number >= 1")
    start, stop, count = *angles, int(parts[2])
    return [start] if count == 1 else [start + (stop - start) * i / (count - 1) for i in range(count)]


def _seeds(text):
    """argparse type of `sweep --seeds`: a comma list of distinct whole numbers >= 0."""
    form = "must be a comma list of distinct whole numbers >= 0"
    try:
        seeds = [_whole(0)(v) for v in text.split(",")]
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{form}, got {text!r}") from None
    if len(set(seeds)) < len(seeds):
        raise argparse.ArgumentTypeError(f"{form}: {text} repeats a seed")
    return seeds


# ---------------------------------------------------------------- parser


class _HelpFormatter(argparse.HelpFormatter):
    """Appends '(default: X)' to an option's help unless it has no default or states it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (not action.option_strings or "default" in text or action.default in (None, False, argparse.SUPPRESS)
                or isinstance(action, (argparse._HelpAction, argparse._VersionAction))):
            return text
        return f"{text} (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser that reads '-1e-4', '-inf' or '-nan' as a value (argparse takes
    them for options), so that the option's range refuses them by name."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|nan)$", re.I)

    def error(self, message):
        """One line naming the option and its range (argparse prints the whole usage
        first), exit status 2."""
        message = re.sub(r"^argument (\S+): must", r"\1 must", message)
        self.exit(2, f"{self.prog}: error: {message} ({self.prog} --help lists the options)\n")


class UsageError(ValueError):
    """A bad combination of options or a bad file: one line, exit status 2."""


MATERIAL = dict(k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5)  # Silbert's reference grain
TANGENTIAL = ("mu", "k_t", "gamma_t")
# resistance sub-models (Scene.rolling / Scene.twisting) and the options of their parameters
RESISTANCE = {"rolling": {"sds": ("k_roll", "gamma_roll", "mu_roll")},
              "twisting": {"sds": ("k_twist", "gamma_twist", "mu_twist"), "marshall": ()}}


def _material_arguments(c, dt_default):
    """The contact-law options every job shares (the values of MATERIAL when not given)."""
    c.add_argument("--model", choices=["hooke", "hertz", "hertz_lammps"], default="hooke", help="normal force law")
    c.add_argument("--k-n", type=_real(0.0, low_open=True), help="normal stiffness (mg/d), > 0 (default: 2e5)")
    c.add_argument("--gamma-n", type=_real(0.0), help="normal damping rate (1/tau), >= 0 (default: 50)")
    c.add_argument("--k-t", type=_real(0.0), help="tangential stiffness (mg/d), >= 0 (default: 2/7 k_n)")
    c.add_argument("--gamma-t", type=_real(0.0), help="tangential damping rate (1/tau), >= 0 (default: 0)")
    c.add_argument("--mu", type=_real(0.0),
                   help="Coulomb friction coefficient, >= 0 (default: 0.5; 0 keeps the frictional scene "
                        "without sliding resistance, as LAMMPS's xmu = 0)")
    c.add_argument("--frictionless", action="store_true",
                   help="no tangential force at all: no history, no rotation (mu, k_t, gamma_t must not be given)")
    c.add_argument("--rolling", choices=sorted(RESISTANCE["rolling"]), default=None,
                   help="rolling resistance (LAMMPS rolling sds: give --k-roll, --gamma-roll, --mu-roll)")
    c.add_argument("--k-roll", type=_real(0.0), help="rolling spring (mg/d), >= 0")
    c.add_argument("--gamma-roll", type=_real(0.0), help="rolling dashpot (m/tau), >= 0")
    c.add_argument("--mu-roll", type=_real(0.0), help="rolling cap coefficient, >= 0")
    c.add_argument("--twisting", choices=sorted(RESISTANCE["twisting"]), default=None,
                   help="twisting resistance (sds: give --k-twist, --gamma-twist, --mu-twist; marshall: "
                        "from the tangential coefficients)")
    c.add_argument("--k-twist", type=_real(0.0), help="twisting spring (mg d per rad), >= 0")
    c.add_argument("--gamma-twist", type=_real(0.0), help="twisting dashpot (m d^2/tau), >= 0")
    c.add_argument("--mu-twist", type=_real(0.0), help="twisting cap (d), >= 0")
    c.add_argument("--dt", type=_real(0.0, low_open=True), default=dt_default,
                   help="time step (tau), > 0; refused above t_c/5 unless --force, warned above t_c/20"
                        + ("" if dt_default else " (default: 1e-4)"))
    c.add_argument("--integrator", choices=["extrapolated", "lammps"], default="extrapolated",
                   help="lammps: exactly LAMMPS's velocity Verlet (fix nve/sphere)")
    c.add_argument("--limit-damping", action="store_true", help="clamp F_n >= 0 (LAMMPS limit_damping)")
    c.add_argument("--float64", action="store_true", help="double precision")
    c.add_argument("--json", action="store_true", help="print one JSON object as the last line")


def _pour_velocity(text):
    """argparse type of --pour-velocity: vx_lo,vx_hi,vy_lo,vy_hi,vz (finite, lo <= hi)."""
    form = "must be vx_lo,vx_hi,vy_lo,vy_hi,vz: 5 numbers (d/tau) with vx_lo <= vx_hi and vy_lo <= vy_hi"
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{form}, got {text!r}") from None
    if len(v) != 5 or not all(map(math.isfinite, v)) or v[0] > v[1] or v[2] > v[3]:
        raise argparse.ArgumentTypeError(f"{form}, got {text!r}")
    return tuple(v)


def _hopper_arguments(c, default):
    c.add_argument("--orifice", type=_real(1.0), default=default,
                   help="hopper orifice diameter (d), >= 1 and < --diameter" + (" (default: 4; hopper only)"
                                                                              if default is None else ""))
    c.add_argument("--half-angle", type=_real(10.0, 80.0), default=None,
                   help="hopper cone half-angle from the vertical (degrees), in [10, 80] (default: 30)")
    c.add_argument("--rough", action="store_true",
                   help="line the round walls with frozen unit grains (a rough hopper's free orifice is "
                        "--orifice - 1 - cos(half-angle))")


def _pour_arguments(c, out):
    """Options of the fill and settling every packing job shares, and its output."""
    c.add_argument("--polydispersity", type=_real(0.0, 0.5, high_open=True), default=0.0,
                   help="diameters uniform in [1-p, 1+p], 0 <= p < 0.5")
    c.add_argument("--seed", type=_whole(0), default=0, help="fill seed")
    c.add_argument("--pour-rate", type=_real(0.0, low_open=True), default=None,
                   help="pour the grains at this rate (grains/tau), > 0, from a 3 d layer above the loose fill's "
                        "top (LAMMPS fix pour); default: all at once on a loose lattice")
    c.add_argument("--pour-fraction", type=_real(0.0, 0.3, low_open=True), default=None,
                   help="pour in batches filling the insertion layer to this volume fraction, in (0, 0.3], one "
                        "batch per fall time through it (LAMMPS fix pour vol); instead of --pour-rate")
    c.add_argument("--pour-velocity", type=_pour_velocity, default=None,
                   help="velocities of poured grains, uniform: vx_lo,vx_hi,vy_lo,vy_hi,vz (d/tau; LAMMPS fix pour "
                        "vel; default 0,0,0,0,0)")
    _material_arguments(c, 1e-4)
    c.add_argument("--float32", dest="float64", action="store_false",
                   help="single precision (default: double, --float64: a packing's overlaps under its own weight "
                        "are a few float32 round-off steps at k_n = 2e5; refused where under 10)")
    c.set_defaults(float64=True)
    c.add_argument("--compensated-positions", action="store_true",
                   help="with --float32: positions with their rounding error carried (Scene.compensated_positions), "
                        "the contact geometry resolved to ~1e-7 d anywhere in the container (float32 is then "
                        "accepted for stiff grains)")
    c.add_argument("--max-steps", type=_whole(0), default=500_000,
                   help="bound on the pour and settling run (it stops once settled)")
    c.add_argument("--settle-ke", type=_real(0.0, low_open=True), default=None,
                   help="settled below this translational kinetic energy per grain (mg d), > 0 (default: 0.4 x the "
                        "elastic energy of a contact carrying one grain's weight, 0.2 (m g)^2 / k_n for Hooke)")
    c.add_argument("--out", default=out, help="HDF5 run file (refused if it exists, unless --overwrite)")
    c.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.add_argument("--force", action="store_true", help="accept dt > t_c/5 (and a dashpot step beyond its limit)")


def _material(args) -> dict:
    """Keyword arguments of the contact law from the options (MATERIAL's values where not
    given). Refuses tangential options with --frictionless."""
    given = [name for name in TANGENTIAL if getattr(args, name) is not None]
    if args.frictionless and given:
        raise UsageError(f"--{given[0].replace('_', '-')} has no effect with --frictionless "
                         "(a frictionless scene has no tangential force)")
    out = {k: default if getattr(args, k) is None else getattr(args, k) for k, default in MATERIAL.items()}
    models, resistance = {}, {}
    for slot, choices in RESISTANCE.items():
        model = getattr(args, slot)
        names = choices.get(model, ())
        for name in (n for options in choices.values() for n in options):
            value = getattr(args, name)
            if value is not None and name not in names:
                raise UsageError(f"--{name.replace('_', '-')} needs --{slot} "
                                 f"{' or '.join(m for m, o in choices.items() if name in o)}")
        missing = [f"--{n.replace('_', '-')}" for n in names if getattr(args, n) is None]
        if missing:
            raise UsageError(f"--{slot} {model} needs {', '.join(missing)} (no defaults)")
        if model is not None and args.frictionless:
            raise UsageError(f"--{slot} needs friction (it acts on rotating grains): drop --frictionless")
        models[slot] = model
        resistance.update({n: getattr(args, n) for n in names})
    return dict(out, dt=args.dt, friction=not args.frictionless, limit_damping=args.limit_damping,
                integrator=args.integrator, resistance=resistance, **models)


# small: a pile that reaches steady flow within minutes on 2 cores (README, Quickstart:
# measured); dt = 2e-4 is t_c/25 (the reference grain's t_c = 4.97e-3 tau)
PRESETS = {"small": dict(theta=23.5, height=10.0, lx=10.0, ly=5.0, dt=2e-4, steps=1_000_000)}
CHUTE_DEFAULTS = dict(theta=24.0, height=20.0, lx=20.0, ly=10.0, dt=1e-4, steps=200_000)


def _chute_arguments(c):
    geometry = dict(low=3.5)
    c.add_argument("--height", type=_real(0.0, low_open=True), help="pile height h (d), > 0 (default: 20)")
    c.add_argument("--lx", type=_real(**geometry), help="box length along the flow (d), >= 3.5 (default: 20)")
    c.add_argument("--ly", type=_real(**geometry), help="box width (d), >= 3.5 (default: 10)")
    c.add_argument("--steps", type=_whole(1), help="time steps after settling, a multiple of --sample-every "
                                                   "(default: 200000)")
    c.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help=f"small: {_describe(PRESETS['small'])} (its values replace the defaults)")
    c.add_argument("--base", choices=["rough", "ordered", "smooth"], default="rough", help="chute base")
    c.add_argument("--polydispersity", type=_real(0.0, 0.5, high_open=True), default=0.0,
                   help="diameters uniform in [1-p, 1+p], 0 <= p < 0.5")
    c.add_argument("--frozen-mass", choices=["infinite", "own"], default="infinite",
                   help="how the rough or ordered base's frozen grains act in contacts: infinite mass (LAMMPS fix "
                        "freeze) or their own (a LAMMPS group that is not integrated)")
    _material_arguments(c, None)
    c.add_argument("--compensated-positions", action="store_true",
                   help="float32 positions with their rounding error carried (Scene.compensated_positions): the "
                        "contact geometry good to ~1e-7 d anywhere in the box, as float64's for the flow, at a "
                        "fraction of float64's cost (README, Measured); not with --float64")
    c.add_argument("--settle-steps", type=_whole(0), default=100_000,
                   help="bound on the settling run before tilting (a pile still moving then is warned about)")
    c.add_argument("--sample-every", type=_whole(1), default=1000, help="steps per chunk and per series sample")
    c.add_argument("--dz", type=_real(0.0, low_open=True), default=1.0, help="profile slab width (d), > 0")
    c.add_argument("--profile-every", type=_whole(1), default=50,
                   help="steps between profile (density, velocity, stress) samples; divides --sample-every")
    c.add_argument("--snapshot-every", type=_whole(1), default=None,
                   help="steps between HDF5 snapshots, a multiple of --sample-every (default: none)")
    c.add_argument("--out", default="chute.h5", help="HDF5 run file (refused if it exists, unless --overwrite)")
    c.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    c.add_argument("--plot", action="store_true", help="also write the PNG figures (jaxdem plot)")
    c.add_argument("--quiet", action="store_true", help="no progress bars")
    c.add_argument("--force", action="store_true", help="accept dt > t_c/5 (and a dashpot step beyond its limit)")
    c.add_argument("--from-data", default=None, metavar="FILE",
                   help="start from a LAMMPS atom_style sphere data file instead of building a pile (box, grains, "
                        "velocities from the file; --height, --lx, --ly, --preset do not apply)")
    c.add_argument("--frozen-type", type=_whole(1), default=None,
                   help="with --from-data: the atom type of the frozen base grains")
    c.add_argument("--resume", default=None, metavar="FILE",
                   help="continue an interrupted run from FILE's checkpoint with FILE's settings (other options "
                        "than --json, --quiet, --plot, --devices are refused)")


def _describe(preset):
    return (f"theta {preset['theta']:g}, h {preset['height']:g}, {preset['lx']:g} x {preset['ly']:g} d, "
            f"dt {preset['dt']:g}, {preset['steps']} steps")


def build_parser():
    p = _Parser(prog="jaxdem", description="Differentiable DEM for granular matter (JAX).")
    p.add_argument("--version", action="version", version=f"jaxdem {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    c = sub.add_parser("collide", help="one binary collision: e_n, t_c, e_t, rebound angle")
    _material_arguments(c, 1e-4)
    c.add_argument("--v-normal", type=_real(0.0, low_open=True), default=1.0, help="approach speed (d/tau), > 0")
    c.add_argument("--v-tangential", type=_real(), default=0.0, help="tangential speed (d/tau)")
    c.add_argument("--omega", type=_real(), default=0.0, help="spin of the moving sphere (rad/tau)")
    c.add_argument("--radius-ratio", type=_real(0.0, 1e3, low_open=True), default=1.0,
                   help="R_1/R_0 of the target sphere, in (0, 1000]")
    c.add_argument("--wall", action="store_true", help="sphere on a flat wall instead of two spheres")
    c.add_argument("--contact-edges", choices=["sampled", "window"], default="sampled",
                   help="window: weight contact forces by their impulse window (smooth e_n)")
    c.add_argument("--force", action="store_true", help="accept dt > t_c/5")
    c.set_defaults(func=_collide)

    c = sub.add_parser("chute", help="chute flow down a rough incline: profiles, regime, Bagnold fit, HDF5")
    c.add_argument("--theta", type=_real(0.0, 90.0, high_open=True),
                   help="tilt angle (degrees), 0 <= theta < 90 (default: 24)")
    c.add_argument("--seed", type=_whole(0), default=0, help="pile seed")
    _chute_arguments(c)
    c.set_defaults(func=_chute)

    c = sub.add_parser("sweep", help="ensemble of chutes over tilt angles (and seeds) in one compiled call")
    c.add_argument("--theta", dest="thetas", type=_angles, default=_angles("18:28:11"),
                   help="tilt angles: start:stop:count or a comma list, each in [0, 90) degrees "
                        "(default: 18:28:11)")
    c.add_argument("--seeds", "--seed", dest="seeds", type=_seeds, default=[0],
                   help="comma list of pile seeds; every seed runs at every theta (default: 0)")
    c.add_argument("--devices", type=_whole(1), default=None,
                   help="XLA CPU devices the members run on side by side, 1 to the member count; the members' "
                        "steps are the same on any count (default: one per core, at most one per member)")
    _chute_arguments(c)
    c.set_defaults(func=_sweep)

    c = sub.add_parser("pack", help="grains poured into a box, a silo or a hopper and settled: packing fraction, "
                                    "coordination, rattlers, plastic contacts")
    c.add_argument("--container", choices=["box", "cylinder", "hopper"], default="box",
                   help="box: periodic in x, y over a floor; cylinder: a silo of --diameter over a floor; hopper: "
                        "the silo over a cone down to a closed orifice of --orifice")
    c.add_argument("--n", type=_whole(1), default=2000, help="number of grains, >= 1")
    c.add_argument("--lx", type=_real(3.5), default=None, help="box length (d), >= 3.5 (default: 10; box only)")
    c.add_argument("--ly", type=_real(3.5), default=None, help="box width (d), >= 3.5 (default: 10; box only)")
    c.add_argument("--side-walls", action="store_true",
                   help="close the box with flat walls at x = 0, lx and y = 0, ly (default: periodic in x, y)")
    c.add_argument("--diameter", type=_real(3.0), default=None,
                   help="silo inner diameter (d), >= 3 (default: 10; cylinder and hopper)")
    _hopper_arguments(c, default=None)
    _pour_arguments(c, "pack.h5")
    c.set_defaults(func=_pack)

    c = sub.add_parser("discharge", help="a hopper filled, settled, opened: discharge rate through the orifice "
                                         "(grains recycled to the top or removed)")
    c.add_argument("--n", type=_whole(2), default=1000, help="number of grains, >= 2")
    c.add_argument("--diameter", type=_real(3.0), default=10.0, help="silo inner diameter (d), >= 3")
    _hopper_arguments(c, default=4.0)
    c.add_argument("--time", type=_real(0.0, low_open=True), default=30.0,
                   help="discharge time after opening (tau), > 0")
    c.add_argument("--interval", type=_real(0.0, low_open=True), default=0.1,
                   help="time between counts (tau), > 0: grains that left are counted and moved at these times")
    c.add_argument("--mode", choices=["recycle", "remove"], default="recycle",
                   help="recycle: discharged grains go back on top at rest (steady fill); remove: parked out of "
                        "the flow")
    c.add_argument("--transient", type=_real(0.0, 1.0, high_open=True), default=0.2,
                   help="fraction of the discharge skipped before the rate is measured, in [0, 1)")
    _pour_arguments(c, "discharge.h5")
    c.set_defaults(func=_discharge)

    c = sub.add_parser("plot", help="PNG figures of a chute, sweep, pack or discharge HDF5 file (or a saved "
                                    "calibration result)")
    c.add_argument("file", help="run file of jaxdem chute, sweep, pack or discharge, or a --out file of "
                                "jaxdem calibrate")
    c.add_argument("--out-dir", default=None, help="directory for the PNGs (default: beside the file)")
    c.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    c.set_defaults(func=_plot)

    c = sub.add_parser("flow-rule", help="Pouliquen's flow rule fitted to the steady members of finished chute "
                                         "and sweep run files (a sweep has one height: give one per height)")
    c.add_argument("files", nargs="+", help="finished jaxdem chute or sweep run files")
    c.add_argument("--h-stop", default=None, metavar="CSV",
                   help="h_stop(theta) measurements: a CSV with the header theta_deg,h_stop[,sigma] (degrees, d); "
                        "without them beta and A enter only as beta/A and the fit is not identifiable")
    c.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    c.set_defaults(func=_flow_rule)
    # more commands from installed packages: entry points of group "jaxdem.commands",
    # each a function(subparsers) that adds its parser and sets func; it must not
    # import the engine (that is the command's own work), or --help gets slow
    for add_commands in _plugins("jaxdem.commands"):
        add_commands(sub)
    p.commands = sub.choices  # command name -> its parser
    return p


_UNSET = object()


def _options_given(argv, command):
    """(the options argv gives explicitly to `command`, whatever their values; every option
    of `command`): argv parsed again with every option's default replaced by a marker."""
    parser = build_parser()
    sub = parser.commands[command]
    flags = {a.dest: a.option_strings[0] for a in sub._actions if a.option_strings and a.dest != "help"}
    sub.set_defaults(**{dest: _UNSET for dest in flags})
    given = parser.parse_args(argv)
    return [flag for dest, flag in flags.items() if getattr(given, dest, _UNSET) is not _UNSET], list(flags.values())


# what a resumed chute or sweep takes from the command line; the rest is the run file's
RESUME_OPTIONS = ("--resume", "--json", "--quiet", "--plot", "--devices")


def _plugins(group):
    """What installed packages register under entry-point group `group`: "jaxdem.commands"
    (functions adding subcommands), "jaxdem.plotters" (functions(path, out_dir) drawing
    a file they recognise, else None). The calibration layer registers both, so the
    library never imports it."""
    return [entry.load() for entry in importlib.metadata.entry_points(group=group)]


# ---------------------------------------------------------------- checks before any work


def _check_out(path, overwrite, resumable=True):
    """--out: its directory exists and is writable; an existing file only with --overwrite."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise UsageError(f"--out {path}: directory {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise UsageError(f"--out {path}: directory {folder} is not writable")
    if os.path.isdir(path):
        raise UsageError(f"--out {path} is a directory")
    if os.path.exists(path) and not overwrite:
        raise UsageError(f"--out {path} exists: pass --overwrite to replace it"
                         + (f" (or --resume {path} to continue an interrupted run)" if resumable else ""))


def _check_run_file(path, option, jobs=("chute", "sweep")):
    """A jaxdem run file of one of `jobs` whose datasets can all be read. Returns its job,
    scene and params attributes, whether it has a checkpoint, and the finished run's
    summary (None if unfinished)."""
    import h5py
    what = f"{option} {path}" if option else path
    if not os.path.exists(path):
        raise UsageError(f"{what}: no such file")
    if not os.path.isfile(path):
        raise UsageError(f"{what}: not a file")
    if not h5py.is_hdf5(path):
        raise UsageError(f"{what}: not an HDF5 file")

    def read(_, obj):  # every dataset a run or a resume reads
        if isinstance(obj, h5py.Dataset):
            obj[()]

    try:
        with h5py.File(path, "r") as f:
            attrs = {k: f.attrs[k] for k in ("job", "scene", "params") if k in f.attrs}
            attrs["checkpoint"] = "checkpoint" in f or "checkpoint.partial" in f
            attrs["summary"] = json.loads(f["final"].attrs["summary"]) if "final" in f else None
            for name in ("series", "profiles", "final", "checkpoint"):
                if name in f:
                    f[name].visititems(read)
    except (OSError, RuntimeError, KeyError, ValueError) as err:
        raise UsageError(f"{what}: unreadable HDF5 file (truncated or corrupt: {err})") from None
    if attrs.get("job") not in jobs or "scene" not in attrs:
        raise UsageError(f"{what}: not a jaxdem {' or '.join(jobs)} run file (job = {attrs.get('job')!r})")
    return attrs


def _chute_checks(args, job):
    """Options of a new chute/sweep run that are wrong together, before any work; fills
    the preset and defaults. Returns the contact law's keyword arguments."""
    if args.from_data is not None:
        for option in ("height", "lx", "ly", "preset"):
            if getattr(args, option) is not None:
                raise UsageError(f"--{option} has no effect with --from-data (the file gives the pile)")
        if args.frozen_type is None:
            raise UsageError("--from-data needs --frozen-type (the atom type of the frozen base)")
        from ..io import read_lammps_data
        types = sorted(set(read_lammps_data(args.from_data)["type"].tolist())) if os.path.isfile(args.from_data) \
            else None
        if types is None:
            raise UsageError(f"--from-data {args.from_data}: no such file")
        if args.frozen_type not in types:
            raise UsageError(f"--frozen-type {args.frozen_type}: no atom of that type in {args.from_data} "
                             f"(its types: {types})")
        if job == "sweep" and len(args.seeds) > 1:
            raise UsageError("--seeds has no effect with --from-data (the file is one pile)")
    elif args.frozen_type is not None:
        raise UsageError("--frozen-type needs --from-data")
    for key, value in {**CHUTE_DEFAULTS, **PRESETS.get(args.preset or "", {})}.items():
        if key != "theta" or job == "chute":
            if getattr(args, key) is None:
                setattr(args, key, value)
    if args.steps % args.sample_every:
        raise UsageError(f"--steps ({args.steps}) must be a multiple of --sample-every ({args.sample_every})")
    if args.sample_every % args.profile_every:
        raise UsageError(f"--sample-every ({args.sample_every}) must be a multiple of --profile-every "
                         f"({args.profile_every})")
    if args.snapshot_every is not None and args.snapshot_every % args.sample_every:
        raise UsageError(f"--snapshot-every ({args.snapshot_every}) must be a multiple of --sample-every "
                         f"({args.sample_every}): snapshots are taken between chunks")
    if args.compensated_positions and args.float64:
        raise UsageError("--compensated-positions has no effect with --float64 (float64 positions need no "
                         "compensation)")
    material = _material(args)
    _check_out(args.out, args.overwrite)
    _x64(args)
    _check_time_step(args, material)
    return material


def _pile_law(args, material):
    """(scene, params, masses, radii) of the time-step check: the law of `material` for the
    pile's smallest and largest grains (diameters 1 -+ p). Imports jax (params), not the engine."""
    import numpy as np

    from ..params import make_params
    from ..scene import Scene
    scene = Scene(normal=args.model, integrator=material["integrator"], friction=material["friction"],
                  rolling=material["rolling"], twisting=material["twisting"])
    params = make_params(scene, **{k: material[k] for k in ("k_n", "gamma_n", "k_t", "gamma_t", "mu", "dt")},
                         **material["resistance"])
    d = np.array([1.0 - args.polydispersity, 1.0 + args.polydispersity])
    return scene, params, d ** 3, 0.5 * d


def _check_time_step(args, material):
    """The time-step refusal (dt > t_c/5, or the dashpot's limit; unless --force) for the
    pile's grains (diameters in [1 - p, 1 + p]) by the check the chute runs
    (`validate.check_time_step`, which reads the scene's law and integrator)."""
    import numpy as np

    from .. import validate as V
    scene, params, mass, radius = _pile_law(args, material)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the run warns once, when it builds the pile
        V.check_time_step(scene, params, mass, radius, np.zeros(2, bool), force=args.force)


def _largest_gamma_n(args, material):
    """The largest gamma_n (1/tau) the time-step check accepts at `material`'s dt: the
    dashpot rate of the heaviest grain's contact (linear in gamma_n) times dt at
    `validate.MAX_DASHPOT_FRACTION` of the integrator's stable limit."""
    from .. import validate as V
    scene, params, mass, radius = _pile_law(args, material)
    rate = V.damping_rate(scene, params.normal.k_n, 1.0, float(mass.max()), r_eff=float(radius.max()))
    return float(V.MAX_DASHPOT_FRACTION * V.dashpot_limit(scene) / (float(rate) * float(params.dt)))


def _cores():
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _use_devices(args, n_members):
    """Splits the CPU into XLA devices for an ensemble's members (a sweep's, a flow-rule
    fit's; `backend.use_cpu_devices`): --devices, or one per core up to the member count.
    Only in a process of its own (a program calling `main` in-process keeps its jax
    configuration)."""
    given = getattr(args, "devices", None)  # (jaxdem chute --resume of a sweep file: the default)
    if given is not None and given > n_members:
        raise UsageError(f"--devices {given}: the run has {n_members} ensemble member(s); give 1 to {n_members}")
    wanted = min(_cores(), n_members) if given is None else given
    if not args.own_process:
        if given is not None:
            warnings.warn(f"--devices {given} not applied: jax was already imported by the program calling "
                          "jaxdem's main, which keeps its own device configuration", stacklevel=2)
        return
    from ..backend import use_cpu_devices
    if wanted > 1 and use_cpu_devices(wanted) and not args.quiet:
        print(f"the {n_members} members run on {wanted} CPU devices side by side (--devices)", file=sys.stderr)


def _x64(args):
    if args.float64:
        import jax
        jax.config.update("jax_enable_x64", True)


# ---------------------------------------------------------------- jobs


def _collide(args):
    material = _material(args)
    _x64(args)
    from ..scenes.collision import collide
    res = collide(model=args.model, **material, v_normal=args.v_normal, v_tangential=args.v_tangential,
                  omega=args.omega, radius_ratio=args.radius_ratio, wall=args.wall, force_dt=args.force,
                  contact_edges=args.contact_edges)
    res.update(model=args.model, wall=args.wall, float64=args.float64, friction=material["friction"])
    if args.json:
        print(json.dumps(res))
        return
    t_c = "did not separate" if res["t_c"] is None else f"{res['t_c']:.6g} tau"
    e_t = "undefined (head-on)" if res["e_t"] is None else f"{res['e_t']:.6g}"
    print(f"{args.model} {'sphere-wall' if args.wall else 'sphere-sphere'} collision, dt = {args.dt:g} tau")
    print(f"  e_n = {res['e_n']:.6g}   t_c = {t_c}   e_t = {e_t}   "
          f"rebound_angle = {res['rebound_angle']:.4g} deg   max_overlap = {res['max_overlap']:.4g} d")


def _build(args, material, theta, seed):
    """The settled, tilted chute of the options (or the LAMMPS data file's, tilted)."""
    from ..scenes import chute as CH
    if args.from_data is not None:
        if not args.quiet:
            print(f"reading chute from {args.from_data} (frozen type {args.frozen_type})", file=sys.stderr)
        return CH.from_lammps_data(args.from_data, args.frozen_type, theta, **material, normal=args.model,
                                   force_dt=args.force, frozen_mass=args.frozen_mass,
                                   compensated_positions=args.compensated_positions)
    config = CH.ChuteConfig(theta=theta, height=args.height, lx=args.lx, ly=args.ly, base=args.base,
                            polydispersity=args.polydispersity, seed=seed)
    if not args.quiet:
        print(f"building chute: h = {config.height:g} d, {config.lx:g} x {config.ly:g} d box, {config.base} base, "
              f"polydispersity {config.polydispersity:g}, seed {seed}", file=sys.stderr)
    return CH.build(config, **material, normal=args.model, settle_steps=args.settle_steps, force_dt=args.force,
                    progress=not args.quiet, frozen_mass=args.frozen_mass,
                    compensated_positions=args.compensated_positions)


def _run_chute_job(args, material, thetas=None, seeds=(0,)):
    from .. import io
    from . import chute_run as CH
    first, *others = [_build(args, material, args.theta if thetas is None else thetas[0], s) for s in seeds]
    meta = CH.run_meta(first, args.steps, sample_every=args.sample_every, dz=args.dz,
                       snapshot_every=args.snapshot_every, profile_every=args.profile_every, thetas=thetas,
                       seeds=list(seeds) if others else None, float64=args.float64)
    with io.RunFile(args.out, first.scene, first.params, meta=meta) as writer:
        res = CH.run_chute(first, args.steps, sample_every=args.sample_every, dz=args.dz, writer=writer,
                           snapshot_every=args.snapshot_every, progress=not args.quiet, thetas=thetas,
                           seeds=others or None, profile_every=args.profile_every)
        out = CH.summary_of(res)
        writer.write_final(res["profiles"], out)
    return _finish(args, out, args.out)


def _finish(args, out, path):
    if args.plot:
        from .plot import plot_file
        out["figures"] = plot_file(path)
    out["out"] = os.path.abspath(path)
    return out


def _resume(args):
    """Continues the interrupted run in args.resume (chute or sweep) with its own
    settings; a finished run is left as it is and its stored summary reported. Options
    that cannot apply to a resumed run are refused by name before the file is read."""
    if getattr(args, "argv", None) is not None:
        given, known = _options_given(args.argv, args.command)
        cannot = [f for f in given if f not in RESUME_OPTIONS]
        applying = ", ".join(o for o in RESUME_OPTIONS[1:] if o in known)
        if cannot:
            raise UsageError(f"--resume continues {args.resume} with the settings stored in it: "
                             f"{', '.join(cannot)} cannot apply (drop {'it' if len(cannot) == 1 else 'them'}, or "
                             f"start a new run without --resume); only {applying} apply")
    attrs = _check_run_file(args.resume, "--resume")
    if not attrs["checkpoint"]:
        raise UsageError(f"--resume {args.resume}: the file has no checkpoint to continue from")
    if attrs["summary"] is not None:
        print(f"jaxdem {args.command}: {args.resume} is a finished run; nothing to resume, the file is left "
              "as it is (its summary follows)", file=sys.stderr)
        return _finish(args, attrs["summary"], args.resume)
    import h5py
    import numpy as np
    with h5py.File(args.resume, "r") as f:
        args.float64 = bool(f.attrs.get("float64", False))  # the run's precision
        if attrs["job"] == "sweep":
            members = np.atleast_1d(f.attrs["thetas"]).size * np.atleast_1d(f.attrs.get("seeds", [0])).size
    if attrs["job"] == "sweep":
        _use_devices(args, int(members))
    _x64(args)
    from . import chute_run as CH
    res = CH.resume_chute(args.resume, progress=not args.quiet)
    return _finish(args, CH.summary_of(res), args.resume)


def _number(x, spec):
    return "n/a" if x is None else format(x, spec)


def _chute(args):
    if args.resume:
        out = _resume(args)
    else:
        out = _run_chute_job(args, _chute_checks(args, "chute"), seeds=(args.seed,))
    if args.json:
        print(json.dumps(out))
        return
    rate = out["particle_steps_per_s"]
    rate = "particle-steps/s not measured (one chunk: it includes compilation)" if rate is None else \
        f"{rate:.3g} particle-steps/s"
    reason = f" ({out['regime_reason']})" if out.get("regime_reason") else ""
    print(f"theta = {out['theta']:g} deg, h = {_number(out['h'], '.3g')} d: regime {out['regime']}{reason}, "
          f"<v_x> = {_number(out['mean_vx'], '.4g')} +- {_number(out.get('mean_vx_sem'), '.2g')} d/tau, "
          f"phi_bulk = {_number(out['phi_bulk'], '.3f')}, "
          f"stress ratio = {_number(out['stress_ratio'], '.4f')} "
          f"(tan theta = {math.tan(math.radians(out['theta'])):.4f}), "
          f"Bagnold A = {_number(out['bagnold_A'], '.4g')}; {rate}; wrote {out['out']}")


def _sweep(args):
    if args.resume:
        out = _resume(args)
    else:
        args.theta = None
        _use_devices(args, len(args.thetas) * len(args.seeds))
        out = _run_chute_job(args, _chute_checks(args, "sweep"), thetas=args.thetas, seeds=args.seeds)
    if args.json:
        print(json.dumps(out))
        return
    sems = out.get("mean_vx_sem") or [None] * len(out["members"])  # (absent from files of earlier versions)
    for (seed, th), reg, v, e in zip(out["members"], out["regime"], out["mean_vx"], sems):
        print(f"seed {seed}, theta = {th:6.2f} deg: {reg:12s} <v_x> = {_number(v, '.4g')} +- {_number(e, '.2g')} d/tau")
    rate = out["particle_steps_per_s"]
    print(f"{'particle-steps/s not measured (one chunk)' if rate is None else f'{rate:.3g} particle-steps/s'}; "
          f"wrote {out['out']}")


def _pack_config(args, container):
    """The fill of a pack or discharge job (`scenes.container.PackConfig`), its options
    checked against each other first."""
    if args.compensated_positions and args.float64:
        raise UsageError("--compensated-positions needs --float32 (float64 positions need no compensation)")
    shape = {"box": ("lx", "ly"), "cylinder": ("diameter",), "hopper": ("diameter", "orifice", "half_angle")}
    for option in ("lx", "ly", "diameter", "orifice", "half_angle"):
        if getattr(args, option, None) is not None and option not in shape[container]:
            raise UsageError(f"--{option.replace('_', '-')} has no effect with --container {container}")
    diameter = args.diameter or 10.0
    orifice = getattr(args, "orifice", None) or 4.0
    if container == "hopper" and not orifice < diameter:
        raise UsageError(f"--orifice must be < --diameter = {diameter:g} d, got {orifice:g}")
    if args.rough and container == "box":
        raise UsageError("--rough has no effect with --container box (it lines round walls)")
    side_walls = getattr(args, "side_walls", False)
    if side_walls and container != "box":
        raise UsageError(f"--side-walls has no effect with --container {container} (it closes a box)")
    if args.pour_rate is not None and args.pour_fraction is not None:
        raise UsageError("--pour-rate and --pour-fraction are two ways to pour: give one")
    if args.pour_velocity is not None and args.pour_rate is None and args.pour_fraction is None:
        raise UsageError("--pour-velocity needs --pour-rate or --pour-fraction (the all-at-once fill starts at rest)")
    return dict(container=container, n=args.n, lx=getattr(args, "lx", None) or 10.0,
                ly=getattr(args, "ly", None) or 10.0, diameter=diameter, orifice=orifice,
                half_angle=args.half_angle or 30.0 if container == "hopper" else 30.0,
                polydispersity=args.polydispersity, seed=args.seed, pour_rate=args.pour_rate, rough=args.rough,
                pour_fraction=args.pour_fraction, side_walls=side_walls,
                pour_velocity=args.pour_velocity or (0.0,) * 5)


def _build_pack(args, config, material):
    from ..scenes import container as P
    config = P.PackConfig(**config)
    import jax.numpy as jnp
    return P, P.build(config, **material, normal=args.model, max_steps=args.max_steps, ke=args.settle_ke,
                      force_dt=args.force, progress=not args.quiet, dtype=jnp.float64 if args.float64 else jnp.float32,
                      compensated_positions=args.compensated_positions)


def _write_fill_run(args, job, config, scene, params, state, summary, series=None, **meta):
    """Writes the run file of a pack or discharge job (meta: job, the fill's config as
    JSON, float64, extras; the series if any (data, units), the state as checkpoint, the
    summary); returns the summary with "out", the file's absolute path."""
    from .. import io
    meta = dict(job=job, config=json.dumps(dataclasses.asdict(config)), **meta, float64=bool(args.float64))
    with io.RunFile(args.out, scene, params, meta=meta) as writer:
        if series is not None:
            writer.append_series(*series)
        writer.write_checkpoint(state)
        writer.write_final({}, summary)
    return dict(summary, out=os.path.abspath(args.out))


def _pack(args):
    """Fill, settle and measure a packing (`scenes.container`); writes the run file."""
    config = _pack_config(args, args.container)
    material = _material(args)
    _check_out(args.out, args.overwrite, resumable=False)
    _x64(args)
    _check_time_step(args, material)
    from .. import io
    P, pack = _build_pack(args, config, material)
    out = _write_fill_run(args, "pack", pack.config, pack.scene, pack.params, pack.state, io.jsonable(P.measure(pack)))
    if args.json:
        print(json.dumps(out))
        return
    print(f"{out['n']} grains in a {out['container']}: {'settled' if out['settled'] else 'NOT settled'} "
          f"({out['settled_reason']}); phi = {_number(out['phi'], '.4f')}, z = {_number(out['z_mean'], '.3f')} "
          f"({_number(out['z_mean_no_rattlers'], '.3f')} without rattlers, k_min = {out['k_min']}; isostatic "
          f"{out['isostatic_z']:g}), rattlers {_number(out['rattler_fraction'], '.3f')}, plastic contacts "
          f"{_number(out['plastic_fraction'], '.3f')}; wrote {out['out']}")


def _discharge(args):
    """Fill and settle a hopper, open it, count the discharge (`scenes.discharge`); writes
    the run file (final state, the cumulative count series, the summary)."""
    config = _pack_config(args, "hopper")
    material = _material(args)
    if args.interval < args.dt:
        raise UsageError(f"--interval must be >= --dt = {args.dt:g} tau, got {args.interval:g}")
    if args.time < 2 * 8 * args.interval / (1.0 - args.transient):
        raise UsageError(f"--time must be >= {2 * 8 * args.interval / (1.0 - args.transient):.4g} tau "
                         "(16 counts after the transient: 8 blocks of 2 for the rate's error), "
                         f"got {args.time:g}")
    _check_out(args.out, args.overwrite, resumable=False)
    _x64(args)
    _check_time_step(args, material)
    from .. import io
    from ..scenes import discharge as D
    _, pack = _build_pack(args, config, material)
    if not pack.settled:
        warnings.warn(f"the hopper was opened unsettled: {pack.reason}", stacklevel=1)
    bar = None
    if not args.quiet:
        from tqdm import tqdm
        bar = tqdm(total=args.time, desc="discharge", dynamic_ncols=True,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.4g}/{total:.4g} tau "
                              "[{elapsed}<{remaining}{postfix}]")

    def progress(t, n):
        if bar is not None:
            bar.set_postfix_str(f"{n} discharged")
            bar.update(t - bar.n)
    try:
        run = D.discharge(pack, args.time, interval=args.interval, mode=args.mode, seed=args.seed,
                          progress=progress)
    finally:
        if bar is not None:
            bar.close()
    out = io.jsonable(D.measure(run, transient=args.transient))
    out.update(settled=pack.settled, settled_reason=pack.reason)
    out = _write_fill_run(args, "discharge", pack.config, run.scene, run.params, run.state, out,
                          series=(dict(time=run.time, discharged=run.discharged, discharged_mass=run.discharged_mass),
                                  dict(time="tau", discharged="grains", discharged_mass="m")), mode=args.mode)
    if args.json:
        print(json.dumps(out))
        return
    print(f"{out['n_discharged']} grains discharged in {out['time_tau']:g} tau through an orifice of "
          f"{out['orifice']:g} d ({out['mode']}; {out['n_inside']} inside at the end): rate = "
          f"{_number(out['rate'], '.4g')} +- {_number(out['rate_sem'], '.2g')} grains/tau after the first "
          f"{out['transient']:g} of the run; wrote {out['out']}")


def _plot(args):
    for plot in _plugins("jaxdem.plotters"):  # files of installed packages (calibration results)
        paths = plot(args.file, args.out_dir)
        if paths is not None:
            break
    else:
        _check_run_file(args.file, "", jobs=("chute", "sweep", "pack", "discharge"))
        if args.out_dir is not None and os.path.exists(args.out_dir) and not os.path.isdir(args.out_dir):
            raise UsageError(f"--out-dir {args.out_dir} is not a directory")
        from .plot import plot_file
        paths = plot_file(args.file, args.out_dir)
    if args.json:
        print(json.dumps({"figures": paths}))
    else:
        print("\n".join(paths))


def _h_stop_rows(path):
    """(theta_deg, h_stop, sigma or None) arrays of an h_stop CSV, every row checked (the
    file and line named in the error)."""
    import csv
    if not os.path.exists(path):
        raise UsageError(f"--h-stop {path}: no such file")
    if not os.path.isfile(path):
        raise UsageError(f"--h-stop {path}: not a file")
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise UsageError(f"--h-stop {path}: not a readable CSV text file ({err})") from None
    header = [c.strip() for c in rows[0]] if rows else []
    if header[:2] != ["theta_deg", "h_stop"] or header[2:] not in ([], ["sigma"]):
        raise UsageError(f"--h-stop {path}: the header must be theta_deg,h_stop[,sigma], got {','.join(header)!r}")
    out = []
    for line, row in enumerate(rows[1:], 2):
        try:
            values = [float(v) for v in row]
        except ValueError:
            raise UsageError(f"--h-stop {path}, row {line}: not numbers: {','.join(row)!r}") from None
        if len(values) != len(header):
            raise UsageError(f"--h-stop {path}, row {line}: {len(values)} values for {len(header)} columns")
        if not 0 < values[0] < 90:
            raise UsageError(f"--h-stop {path}, row {line}: theta_deg must be in (0, 90), got {values[0]:g}")
        if not all(math.isfinite(v) and v > 0 for v in values[1:]):
            raise UsageError(f"--h-stop {path}, row {line}: h_stop (and sigma) must be finite and > 0")
        out.append(values)
    if not out:
        raise UsageError(f"--h-stop {path}: no rows")
    cols = list(zip(*out))
    return cols[0], cols[1], cols[2] if len(header) == 3 else None


def _flow_rule(args):
    """Pouliquen's flow rule (`analysis.flow_rule_fit`) over the steady members of the files."""
    stop = _h_stop_rows(args.h_stop) if args.h_stop is not None else (None, None, None)
    points, skipped = [], []
    for path in args.files:
        summary = _check_run_file(path, "")["summary"]
        if summary is None:
            raise UsageError(f"{path}: an unfinished run (no summary): continue it with --resume first")
        keys = {"theta_deg": "theta", "h": "h", "mean_vx": "mean_vx", "mean_vx_sem": "mean_vx_sem",
                "regime": "regime"}
        if not isinstance(summary["mean_vx"], list):  # a chute file: one member
            summary = {key: [value] for key, value in summary.items()}
        n = len(summary["mean_vx"])  # mean_vx_sem is absent from files of earlier versions
        columns = {name: summary.get(key, [None] * n) for name, key in keys.items()}
        for k, values in enumerate(zip(*columns.values())):
            row = dict(file=os.path.abspath(path), member=k, **dict(zip(columns, values)))
            (points if row["regime"] == "steady" else skipped).append(row)
    if not points:
        raise UsageError("no steady member in the files (the flow rule describes steady flows; the members' "
                         f"regimes: {sorted(set(r['regime'] for r in skipped))})")
    from ..analysis import flow_rule_fit
    sems = [r["mean_vx_sem"] for r in points]
    weighted = all(e is not None and math.isfinite(e) and e > 0 for e in sems)
    try:
        fit = flow_rule_fit([r["theta_deg"] for r in points], [r["h"] for r in points],
                            [r["mean_vx"] for r in points], V_sigma=sems if weighted else None,
                            stop_theta_deg=stop[0], stop_h=stop[1], stop_sigma=stop[2])
    except ValueError as err:  # a steady member the rule cannot take (e.g. V <= 0)
        raise UsageError(f"flow rule: {err}") from None
    for r, fr in zip(points, fit.pop("predicted_froude")):
        r["predicted_froude"] = fr
    out = dict(fit, steady=points, skipped=skipped, h_stop_rows=0 if stop[0] is None else len(stop[0]),
               weighted=weighted, weighted_reason="" if weighted else
               "unweighted: a steady member has no mean_vx_sem (not estimable, or a file of an earlier version)")
    if args.json:
        print(json.dumps(out))
        return
    label = "identifiable" if out["identifiable"] else f"NOT identifiable ({out['identifiable_reason']})"
    print(f"flow rule over {len(points)} steady members ({len(skipped)} not steady, left out) and "
          f"{out['h_stop_rows']} h_stop rows: beta = {_number(out['beta'], '.4g')}, A = {_number(out['A'], '.4g')} d, "
          f"theta_1 = {_number(out['theta1'], '.3f')}, theta_2 = {_number(out['theta2'], '.3f')} deg; {label}; "
          f"{'V weighted by mean_vx_sem' if weighted else out['weighted_reason']}")


COMPILE_CACHE_MAX_BYTES = 2 ** 30


def _persistent_compile_cache():
    """Points jax's persistent compilation cache at ${XDG_CACHE_HOME:-~/.cache}/jaxdem/jax-compilation
    (at most COMPILE_CACHE_MAX_BYTES, least recently used entries dropped), every compile
    cached, so that a command run again loads its compiled programs instead of compiling
    them (jax-md's import alone compiles ~120 small programs). jax's own settings win:
    JAX_COMPILATION_CACHE_DIR puts it elsewhere, JAX_ENABLE_COMPILATION_CACHE=false turns
    it off. Only for a process that has not imported jax yet: a program that calls `main`
    in-process keeps its own jax configuration."""
    if "jax" in sys.modules:
        return
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    defaults = {"JAX_COMPILATION_CACHE_DIR": os.path.join(base, "jaxdem", "jax-compilation"),
                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
                "JAX_COMPILATION_CACHE_MAX_SIZE": str(COMPILE_CACHE_MAX_BYTES)}
    for key, value in defaults.items():
        os.environ.setdefault(key, value)


def main(argv=None) -> int:
    """Runs the command in argv (default sys.argv[1:]); returns the exit status: 0, or 2
    for bad input (with one line on stderr)."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # --help, --version and argument errors
        return stop.code
    args.argv = list(sys.argv[1:] if argv is None else argv)
    args.own_process = "jax" not in sys.modules
    _persistent_compile_cache()
    seen = set()

    def one_line(message, category, filename, lineno, file=None, line=None):
        text = str(message)
        if text not in seen:  # the same warning once per command
            seen.add(text)
            print(f"jaxdem {args.command}: warning: {text}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("always", UserWarning)
        warnings.showwarning = one_line
        try:
            args.func(args)
        except ValueError as err:  # UsageError, and the library's refusals of bad input
            print(f"jaxdem {args.command}: error: {err}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            hint = getattr(args, "interrupt_hint", None)  # a plugin command's own (its file names the resume)
            print(f"jaxdem {args.command}: interrupted{hint if hint is not None else _resume_hint(args)}",
                  file=sys.stderr)
            return 130
    return 0


def _resume_hint(args):
    """How to continue an interrupted chute or sweep run ('' for other commands or before its file exists)."""
    path = getattr(args, "resume", None) or (getattr(args, "out", None) if hasattr(args, "resume") else None)
    if path is None or not os.path.isfile(path):
        return ""
    return (f"; {path} keeps every finished chunk: continue with jaxdem {args.command} --resume {path}")


if __name__ == "__main__":
    sys.exit(main())
