"""The `jaxdem` command line. Every job is a subcommand; `--json` makes the last line of
output one JSON object (key names are stable: scripts depend on them)."""
from __future__ import annotations

import argparse
import json
import sys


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


def build_parser():
    p = argparse.ArgumentParser(prog="jaxdem", description="Differentiable DEM for granular matter (JAX).")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collide", help="one binary collision: e_n, t_c, e_t, rebound angle")
    c.add_argument("--model", choices=["hooke", "hertz", "hertz_lammps"], default="hooke")
    c.add_argument("--k-n", type=float, default=2e5, help="normal stiffness (mg/d), > 0")
    c.add_argument("--gamma-n", type=float, default=50.0, help="normal damping (1/tau), >= 0")
    c.add_argument("--k-t", type=float, default=None, help="tangential stiffness (default 2/7 k_n)")
    c.add_argument("--gamma-t", type=float, default=0.0, help="tangential damping (1/tau), >= 0")
    c.add_argument("--mu", type=float, default=0.5, help="friction coefficient, >= 0 (0: frictionless)")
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
    return p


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
