"""Where the time of one jaxdem step goes (N = 10k, float32 by default, history on).

Times each phase of `jaxdem.engine.integrate.step` jitted on its own (drift,
needs_rebuild, rebuild = neighbors.update + history remap, with jax-md's own update
alongside; kick = forces + half kick), plus the pair and wall force kernels alone and a
full `jaxdem.rollout` scan step, on the benchmark configuration of bench_step.py (best of
--reps; the machine may be shared). Prints the table (results/profile_step_*.txt holds a
past one).

    python experiments/profile_step.py [--n 10000] [--x64] [--frictionless]
"""
import argparse
import os
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import CACHE, best_time  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--x64", action="store_true")
    ap.add_argument("--frictionless", action="store_true")
    ap.add_argument("--integrator", default="extrapolated")
    ap.add_argument("--reps", type=int, default=10, help="calls per round (best is kept)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds, each after waiting for a quiet machine")
    ap.add_argument("--scan", type=int, default=200)
    ap.add_argument("--max-wait", type=float, default=10.0, help="seconds to wait for a quiet machine per round")
    ap.add_argument("--settle-steps", type=int, default=15000, help="LAMMPS settling of the pack (bench_config)")
    args = ap.parse_args()

    import jax
    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import jaxdem
    from bench_config import cached_pack
    from jaxdem.engine import forces as F
    from jaxdem.engine import integrate as I
    from jaxdem.engine import neighbors as nb

    pos, vel, omega, box, _ = cached_pack(args.n, 0.58, 20.0, cache_dir=CACHE, settle_steps=args.settle_steps,
                                          lmp=shutil.which("lmp"))
    fr = not args.frictionless
    scene = jaxdem.Scene(box=(box[0], box[1], box[2] + 2.0), boundary="periodic_xy", friction=fr, rotation=fr,
                         walls=(jaxdem.PlaneWall(),), integrator=args.integrator)
    params = jaxdem.make_params(scene)
    state = jaxdem.init_state(scene, params, pos, 0.5, velocity=vel, angular_velocity=omega if fr else None)
    state, _, _ = jaxdem.run(scene, params, state, 10, chunk=10)  # a few steps: force_prev etc. realistic
    print(f"N={args.n} {'float64' if args.x64 else 'float32'} {'history' if fr else 'frictionless'} "
          f"integrator={args.integrator} K={state.neighbor.idx.shape[1]}")

    def bench(name, fn, *a, reps=None, steps=1):
        t, n_quiet = best_time(fn, *a, reps=reps or args.reps, rounds=args.rounds, max_wait_s=args.max_wait)
        print(f"  {name:38s} {1e3 * t / steps:8.3f} ms   ({args.n * steps / t / 1e6:7.2f} M p/s; "
              f"quiet rounds {n_quiet}/{args.rounds}){'' if n_quiet else ' CONTENDED'}")
        return t

    def kin_of(s):
        return F.kinematics(s.position, s.velocity, s.velocity, s.angular_velocity, s.angular_velocity,
                            s.radius, s.mass, s.frozen)

    t_drift = bench("drift", jax.jit(lambda p, s: I.drift(scene, p, s)), params, state)
    t_need = bench("needs_rebuild", jax.jit(lambda s: I.needs_rebuild(scene, s)), state)
    bench("maybe_rebuild(False) (cond, no rebuild)",
          jax.jit(lambda s: I.maybe_rebuild(scene, s, jnp.zeros((), bool))), state)
    t_reb = bench("rebuild (neighbors.update + remap)", jax.jit(lambda s: I.rebuild(scene, s)), state, reps=3)
    bench("  neighbors.update alone", jax.jit(lambda s: nb.update(scene, s.neighbor, s.position)), state, reps=3)
    bench("  jax-md neighbor.update alone (not used)", jax.jit(lambda s: s.neighbor.update(s.position)), state,
          reps=3)
    if fr:
        bench("  remap_history alone", jax.jit(lambda s: nb.remap_history(s.neighbor.idx, s.neighbor.idx,
                                                                           s.history)), state, reps=3)
    t_kick = bench("kick (all forces + half kick)", jax.jit(lambda p, s: I.kick(scene, p, s)), params, state)
    bench("  pair_forces alone",
          jax.jit(lambda p, s: F.pair_forces(scene, p, kin_of(s), s.neighbor.idx, s.history)), params, state)
    bench("  wall_forces alone", jax.jit(lambda p, s: F.wall_forces(scene, p, kin_of(s), s.wall_history)),
          params, state)
    bench("one step, jitted alone", jax.jit(lambda p, s: I.step(scene, p, s)), params, state)
    scan = jax.jit(lambda p, s: jaxdem.rollout(scene, p, s, args.scan)[0])
    t_scan = bench(f"scan of {args.scan} steps, per step", scan, params, state, reps=3, steps=args.scan) / args.scan
    print(f"  => scan step {1e3 * t_scan:.3f} ms = {args.n / t_scan / 1e6:.2f} M p-steps/s; "
          f"drift+need+kick = {1e3 * (t_drift + t_need + t_kick):.3f} ms; one rebuild = "
          f"{t_reb / t_scan:.1f} scan steps")


if __name__ == "__main__":
    main()
