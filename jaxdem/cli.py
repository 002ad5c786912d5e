"""The `jaxdem` command line. Every job is a subcommand; `--json` makes the last line of
output one JSON object (key names are stable: scripts depend on them)."""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _collide(args):
    if args.float64:
        import jax
        jax.config.update("jax_enable_x64", True)
    from .collide import collide
    res = collide(model=args.model, k_n=args.k_n, gamma_n=args.gamma_n, k_t=args.k_t, gamma_t=args.gamma_t,
                  mu=args.mu, v_normal=args.v_normal, v_tangential=args.v_tangential, omega=args.omega,
                  radius_ratio=args.radius_ratio, dt=args.dt, wall=args.wall, force_dt=args.force,
                  integrator=args.integrator, limit_damping=args.limit_damping,
                  contact_edges=args.contact_edges)
    res.update(model=args.model, wall=args.wall, float64=args.float64)
    if args.json:
        print(json.dumps(res))
    else:
        t_c = "did not separate" if res["t_c"] is None else f"{res['t_c']:.6g} tau"
        e_t = "undefined (head-on)" if res["e_t"] is None else f"{res['e_t']:.6g}"
        print(f"{args.model} {'sphere-wall' if args.wall else 'sphere-sphere'} collision, dt = {args.dt:g} tau")
        print(f"  e_n = {res['e_n']:.6g}   t_c = {t_c}   e_t = {e_t}   "
              f"rebound_angle = {res['rebound_angle']:.4g} deg   max_overlap = {res['max_overlap']:.4g} d")


PRESETS = {"small": dict(theta=24.0, height=10.0, lx=10.0, ly=5.0, steps=50_000)}
CHUTE_DEFAULTS = dict(theta=24.0, height=20.0, lx=20.0, ly=10.0, steps=200_000)


def _x64(args):
    if args.float64:
        import jax
        jax.config.update("jax_enable_x64", True)


def _chute_setup(args):
    """ChuteConfig and built chute from the common chute/sweep arguments."""
    from . import chute as CH
    for key, value in {**CHUTE_DEFAULTS, **PRESETS.get(args.preset or "", {})}.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    theta = args.theta if isinstance(args.theta, float) else args.theta[0]
    config = CH.ChuteConfig(theta=theta, height=args.height, lx=args.lx, ly=args.ly, base=args.base,
                            polydispersity=args.polydispersity, seed=args.seed)
    if not args.quiet:
        print(f"building chute: {config}", file=sys.stderr)
    chute = CH.build(config, **_material(args))
    return config, chute


def _run_chute_job(args, thetas=None):
    import dataclasses
    from . import chute as CH
    from . import io
    _x64(args)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be >= 1, got {args.steps}")
    config, chute = _chute_setup(args)
    others = []
    for seed in getattr(args, "seeds", None) or []:
        if seed != config.seed:
            others.append(CH.build(dataclasses.replace(config, seed=seed), **_material(args)))
    meta = CH.run_meta(chute, args.steps, sample_every=args.sample_every, dz=args.dz,
                       snapshot_every=args.snapshot_every, profile_every=args.profile_every, thetas=thetas,
                       seeds=[config.seed] + [o.config.seed for o in others] if others else None,
                       float64=args.float64)
    with io.RunFile(args.out, chute.scene, chute.params, meta=meta) as writer:
        res = CH.run_chute(chute, args.steps, sample_every=args.sample_every, dz=args.dz, writer=writer,
                           snapshot_every=args.snapshot_every, progress=not args.quiet, thetas=thetas,
                           seeds=others or None, profile_every=args.profile_every)
        writer.write_final(res["profiles"], CH.summary_of(res))
    out = CH.summary_of(res)
    if args.plot:
        from .plot import plot_file
        out["figures"] = plot_file(args.out)
    out["out"] = args.out
    return out


def _resume(args):
    """Continues the interrupted run in args.resume (chute or sweep) with its own settings."""
    import h5py
    with h5py.File(args.resume, "r") as f:
        args.float64 = bool(f.attrs.get("float64", False))  # the run's precision
    _x64(args)
    from . import chute as CH
    res = CH.resume_chute(args.resume, progress=not args.quiet)
    out = CH.summary_of(res)
    if args.plot:
        from .plot import plot_file
        out["figures"] = plot_file(args.resume)
    args.out = out["out"] = args.resume
    return out


def _chute(args):
    out = _resume(args) if args.resume else _run_chute_job(args)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"theta = {out['theta']:g} deg, h = {out['h']:.3g} d: regime {out['regime']}, <v_x> = {out['mean_vx']:.4g} "
              f"d/tau, phi_bulk = {out['phi_bulk']:.3f}, stress ratio = {out['stress_ratio']:.4f} "
              f"(tan theta = {np.tan(np.deg2rad(out['theta'])):.4f}), Bagnold A = {out['bagnold_A']:.4g}; "
              f"{out['particle_steps_per_s']:.3g} particle-steps/s; wrote {args.out}")


def _parse_range(text):
    """'a:b:n' -> n evenly spaced values from a to b; 'a,b,c' -> the list."""
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3 or int(parts[2]) < 1:
            raise ValueError(f"--theta range must be start:stop:count with count >= 1, got {text!r}")
        return list(np.linspace(float(parts[0]), float(parts[1]), int(parts[2])))
    return [float(t) for t in text.split(",")]


def _sweep(args):
    if args.resume:
        out = _resume(args)
    else:
        thetas = _parse_range(args.theta_range)
        args.theta = thetas[0]
        if args.seeds:
            args.seeds = [int(v) for v in args.seeds.split(",")]
            args.seed = args.seeds[0]
        out = _run_chute_job(args, thetas=thetas)
    if args.json:
        print(json.dumps(out))
    else:
        for (seed, th), reg, v in zip(out["members"], out["regime"], out["mean_vx"]):
            print(f"seed {seed}, theta = {th:6.2f} deg: {reg:12s} <v_x> = {v:.4g} d/tau")
        print(f"{out['particle_steps_per_s']:.3g} particle-steps/s; wrote {args.out}")


def _plot(args):
    paths = None
    for plotter in _plugins("jaxdem.plotters"):  # e.g. saved calibration results
        paths = plotter(args.file, args.out_dir)
        if paths is not None:
            break
    if paths is None:
        from .plot import plot_file
        paths = plot_file(args.file, args.out_dir)
    if args.json:
        print(json.dumps({"figures": paths}))
    else:
        print("\n".join(paths))


def _material_arguments(c):
    """The contact-law options every job shares."""
    c.add_argument("--model", choices=["hooke", "hertz", "hertz_lammps"], default="hooke")
    c.add_argument("--k-n", type=float, default=2e5, help="normal stiffness (mg/d), > 0")
    c.add_argument("--gamma-n", type=float, default=50.0, help="normal damping (1/tau), >= 0")
    c.add_argument("--k-t", type=float, default=None, help="tangential stiffness (default 2/7 k_n)")
    c.add_argument("--gamma-t", type=float, default=0.0, help="tangential damping (1/tau), >= 0")
    c.add_argument("--mu", type=float, default=0.5, help="friction coefficient, >= 0 (0: frictionless)")


def _material(args):
    """Keyword arguments of `chute.build` from the material options."""
    return dict(k_n=args.k_n, gamma_n=args.gamma_n, k_t=args.k_t, gamma_t=args.gamma_t, mu=args.mu, dt=args.dt,
                normal=args.model, integrator=args.integrator, limit_damping=args.limit_damping,
                settle_steps=args.settle_steps)


def _chute_arguments(c):
    c.add_argument("--height", type=float, default=None, help="pile height h (d), > 0 (default 20)")
    c.add_argument("--lx", type=float, default=None, help="box length along the flow (d), >= 3.5 (default 20)")
    c.add_argument("--ly", type=float, default=None, help="box width (d), >= 3.5 (default 10)")
    c.add_argument("--steps", type=int, default=None, help="time steps after settling (default 200000)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--preset", choices=sorted(PRESETS), default=None,
                   help="small: theta 24, h 10, 10 x 5, 50000 steps (minutes on 2 cores)")
    c.add_argument("--base", choices=["rough", "ordered", "smooth"], default="rough")
    c.add_argument("--polydispersity", type=float, default=0.0, help="diameters uniform in [1-p, 1+p], 0 <= p < 0.5")
    _material_arguments(c)
    c.add_argument("--dt", type=float, default=1e-4, help="time step (tau)")
    c.add_argument("--integrator", choices=["extrapolated", "lammps"], default="extrapolated")
    c.add_argument("--limit-damping", action="store_true", help="clamp F_n >= 0")
    c.add_argument("--settle-steps", type=int, default=100_000, help="bound on the settling run before tilting")
    c.add_argument("--sample-every", type=int, default=1000, help="steps per chunk and per sample")
    c.add_argument("--dz", type=float, default=1.0, help="profile slab width (d)")
    c.add_argument("--profile-every", type=int, default=50,
                   help="steps between profile (density, velocity, stress) samples; divides --sample-every")
    c.add_argument("--snapshot-every", type=int, default=None, help="steps between HDF5 snapshots")
    c.add_argument("--out", default="chute.h5", help="HDF5 run file")
    c.add_argument("--plot", action="store_true", help="also write the PNG figures (jaxdem plot)")
    c.add_argument("--float64", action="store_true", help="double precision")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    c.add_argument("--resume", default=None, metavar="FILE",
                   help="continue an interrupted run from FILE's checkpoint (its settings; other options ignored)")


def build_parser():
    p = argparse.ArgumentParser(prog="jaxdem", description="Differentiable DEM for granular matter (JAX).")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collide", help="one binary collision: e_n, t_c, e_t, rebound angle")
    _material_arguments(c)
    c.add_argument("--v-normal", type=float, default=1.0, help="approach speed (d/tau), > 0")
    c.add_argument("--v-tangential", type=float, default=0.0, help="tangential speed (d/tau)")
    c.add_argument("--omega", type=float, default=0.0, help="spin of the moving sphere (rad/tau)")
    c.add_argument("--radius-ratio", type=float, default=1.0, help="R_1/R_0 of the target sphere")
    c.add_argument("--dt", type=float, default=1e-4, help="time step (tau), <= t_c/5 unless --force")
    c.add_argument("--wall", action="store_true", help="sphere on a flat wall instead of two spheres")
    c.add_argument("--integrator", choices=["extrapolated", "lammps"], default="extrapolated")
    c.add_argument("--contact-edges", choices=["sampled", "window"], default="sampled",
                   help="window: weight contact forces by their impulse window (smooth e_n)")
    c.add_argument("--limit-damping", action="store_true", help="clamp F_n >= 0")
    c.add_argument("--float64", action="store_true", help="double precision")
    c.add_argument("--force", action="store_true", help="accept dt > t_c/5")
    c.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    c.set_defaults(func=_collide)

    c = sub.add_parser("chute", help="chute flow down a rough incline: profiles, regime, Bagnold fit, HDF5")
    c.add_argument("--theta", type=float, default=None, help="tilt angle (degrees), 0 <= theta < 90 (default 24)")
    _chute_arguments(c)
    c.set_defaults(func=_chute)

    c = sub.add_parser("sweep", help="ensemble of chutes over tilt angles in one compiled call")
    c.add_argument("--theta", dest="theta_range", default="18:28:11",
                   help="tilt angles: start:stop:count or a comma list (degrees)")
    c.add_argument("--seeds", default=None, help="comma list of pile seeds; every seed runs at every theta")
    _chute_arguments(c)
    c.set_defaults(func=_sweep, theta=None)

    c = sub.add_parser("plot", help="PNG figures of a chute or sweep HDF5 file")
    c.add_argument("file")
    c.add_argument("--out-dir", default=None, help="directory for the PNGs (default: beside the file)")
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=_plot)
    for add_commands in _plugins("jaxdem.commands"):  # e.g. `jaxdem calibrate` (calibrate/cli.py)
        add_commands(sub)
    return p


def _plugins(group):
    """Objects registered under an entry-point group by installed packages (the
    calibration layer registers its command and plotter this way, so the library
    never imports it)."""
    from importlib.metadata import entry_points
    return [ep.load() for ep in entry_points(group=group)]


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except ValueError as err:
        print(f"jaxdem {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
