"""Where the time of one jaxdem step goes (N = 10k, float32 by default, history on).

Times each phase of `jaxdem.integrate.step` jitted on its own (drift, needs_rebuild,
rebuild = neighbors.update + history remap, with jax-md's own update alongside; kick = forces + half kick), plus the pair
and wall force kernels alone and a full `lax.scan` step, on the benchmark configuration
of bench_step.py (best of --reps; the machine may be shared). Usage: python experiments/profile_step.py [--n 10000] [--x64] [--frictionless]
"""
import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

ap = argparse.ArgumentParser()
ap.add_argument("--n", type=int, default=10000)
ap.add_argument("--x64", action="store_true")
ap.add_argument("--frictionless", action="store_true")
ap.add_argument("--integrator", default="extrapolated")
ap.add_argument("--reps", type=int, default=10, help="calls per round (best is kept)")
ap.add_argument("--rounds", type=int, default=3, help="rounds, each after waiting for a quiet machine")
ap.add_argument("--scan", type=int, default=200)
ap.add_argument("--max-wait", type=float, default=10.0, help="seconds to wait for a quiet machine per rep")
args = ap.parse_args()

import jax
if args.x64:
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp

import jaxdem
from jaxdem.engine import forces as F
from jaxdem.engine import integrate as I
from jaxdem.engine import neighbors as nb
from jaxdem.engine import rollout as simulate
from bench_config import cached_pack
from cpu_load import LoadMeter, wait_for_quiet
import shutil

pos, vel, omega, box, info = cached_pack(args.n, 0.58, 20.0, cache_dir=os.path.join(HERE, "results", "cache"),
                                         settle_steps=15000, lmp=shutil.which("lmp"))
fr = not args.frictionless
scene = jaxdem.Scene(box=(box[0], box[1], box[2] + 2.0), boundary="periodic_xy", friction=fr, rotation=fr,
                     walls=(jaxdem.PlaneWall(),), integrator=args.integrator)
params = jaxdem.make_params(scene)
state = jaxdem.init_state(scene, params, pos, 0.5, velocity=vel, angular_velocity=omega if fr else None)
# a few steps so that force_prev etc. are realistic
state, _ = simulate._rollout_jit(scene, params, state, 10, None, False)
print(f"N={args.n} {'float64' if args.x64 else 'float32'} {'history' if fr else 'frictionless'} "
      f"integrator={args.integrator} K={state.neighbor.idx.shape[1]}")


def bench(name, fn, *a, reps=None, steps=1):
    reps = reps or args.reps
    out = fn(*a)
    jax.block_until_ready(out)
    best_q, best_any, n_quiet = float("inf"), float("inf"), 0
    for _ in range(args.rounds):
        wait_for_quiet(max_wait_s=args.max_wait)
        jax.block_until_ready(fn(*a))  # wake the thread pool, warm the caches
        m = LoadMeter()
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            jax.block_until_ready(fn(*a))
            ts.append(time.perf_counter() - t)
        best_any = min(best_any, min(ts))
        if m.foreign_cores() < 0.2:
            n_quiet += 1
            best_q = min(best_q, min(ts))
    t = best_q if n_quiet else best_any
    print(f"  {name:38s} {1e3 * t / steps:8.3f} ms   ({args.n * steps / t / 1e6:7.2f} M p/s; quiet rounds {n_quiet}/{args.rounds})"
          f"{'' if n_quiet else ' CONTENDED'}")
    return t


def kin_of(s):
    return F.kinematics(s.position, s.velocity, s.velocity, s.angular_velocity, s.angular_velocity,
                        s.radius, s.mass, s.frozen)


drift = jax.jit(lambda p, s: I.drift(scene, p, s))
need = jax.jit(lambda s: I.needs_rebuild(scene, s))
rebuild = jax.jit(lambda s: I.rebuild(scene, s))
nl_update = jax.jit(lambda s: nb.update(scene, s.neighbor, s.position))
jaxmd_update = jax.jit(lambda s: s.neighbor.update(s.position))
remap = jax.jit(lambda s: nb.remap_history(s.neighbor.idx, s.neighbor.idx, s.history)) if fr else None
kick = jax.jit(lambda p, s: I.kick(scene, p, s))
pair = jax.jit(lambda p, s: F.pair_forces(scene, p, kin_of(s), s.neighbor.idx, s.history))
wall = jax.jit(lambda p, s: F.wall_forces(scene, p, kin_of(s), s.wall_history))
step1 = jax.jit(lambda p, s: I.step(scene, p, s))
cond_only = jax.jit(lambda s: I.maybe_rebuild(scene, s, jnp.zeros((), bool)))

t_drift = bench("drift", drift, params, state)
t_need = bench("needs_rebuild", need, state)
t_cond = bench("maybe_rebuild(False) (cond, no rebuild)", cond_only, state)
t_reb = bench("rebuild (neighbors.update + remap)", rebuild, state, reps=3)
bench("  neighbors.update alone", nl_update, state, reps=3)
bench("  jax-md neighbor.update alone (not used)", jaxmd_update, state, reps=3)
if fr:
    bench("  remap_history alone", remap, state, reps=3)
t_kick = bench("kick (all forces + half kick)", kick, params, state)
bench("  pair_forces alone", pair, params, state)
bench("  wall_forces alone", wall, params, state)
bench("one step, jitted alone", step1, params, state)


def scan_steps(p, s):
    return simulate.rollout(scene, p, s, args.scan)[0]


scan = jax.jit(scan_steps)
t_scan = bench(f"scan of {args.scan} steps, per step", lambda p, s: scan(p, s), params, state, reps=3,
               steps=args.scan) / args.scan
print(f"  => scan step {1e3 * t_scan:.3f} ms = {args.n / t_scan / 1e6:.2f} M p-steps/s; "
      f"drift+need+kick = {1e3 * (t_drift + t_need + t_kick):.3f} ms; one rebuild = "
      f"{t_reb / t_scan:.1f} scan steps")
