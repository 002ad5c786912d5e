"""A/B timings of the frictional step at N = 10k float32 under runtime variants
(nothing in jaxdem/ is edited; variants monkeypatch in this process only).

Variants: base; 'barrier' = lax.optimization_barrier on the outputs of
contact.contact_force; 'slip_barrier' = barrier on forces._slip's result (the contact-
point slip velocities); 's_barrier' = contact_force with a barrier on the projected
spring s, the damping vector and f_n; 'both' = slip_barrier + s_barrier (barriers stop
XLA from re-fusing the whole tangential chain into every f_t / history output);
(XLA CPU drops optimization_barrier: these equal base); 'mat_slip' / 'mat_s' /
'mat_both': the same points materialised ('mat_all': mat_s + contact_force's outputs) through a lax.cond on a runtime predicate
(a real fusion boundary); 'lammps' integrator; 'norot' friction without rotation;
'frictionless'. Tokens combine with '+', e.g. 'mat_s+lammps'.
Runs are interleaved (A B C ... A B C ...) and the best of --reps is reported, because
the machine is shared. Usage: python experiments/profile_variants.py [--n 10000] [--x64]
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
ap.add_argument("--steps", type=int, default=100)
ap.add_argument("--reps", type=int, default=4)
ap.add_argument("--max-wait", type=float, default=20.0)
ap.add_argument("--variants", nargs="+", default=["base", "mat_slip", "mat_s", "mat_both", "lammps", "norot",
                                                 "frictionless"])
args = ap.parse_args()

import jax
if args.x64:
    jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from jax import lax

import jaxdem
from jaxdem import contact as C
from jaxdem import forces as F
from jaxdem import integrate as I
from jaxdem import simulate
from cpu_load import LoadMeter, wait_for_quiet

import glob
path = sorted(glob.glob(os.path.join(HERE, "results", "cache", f"pack_N{args.n}_*settle15000.npz")))[0]
z = np.load(path)
pos, vel, omega, box = z["position"], z["velocity"], z["angular_velocity"], tuple(z["box"])

orig_contact_force = C.contact_force
orig_slip = F._slip


def barrier_contact_force(*a, **k):
    return lax.optimization_barrier(orig_contact_force(*a, **k))


def barrier_slip(*a, **k):
    return lax.optimization_barrier(orig_slip(*a, **k))


_MAT_PRED = [None]


def materialise(x):
    """Forces XLA CPU to write `x` to memory once (a lax.cond on a runtime predicate is
    a fusion boundary; XLA CPU drops optimization_barrier, so that does not work)."""
    return lax.cond(_MAT_PRED[0], lambda v: v, lambda v: jax.tree.map(jnp.zeros_like, v), x)


def mat_slip(*a, **k):
    return materialise(orig_slip(*a, **k))


def contact_force_mat_all(*a, **k):
    return materialise(contact_force_s_barrier(*a, **k))


def contact_force_s_barrier(scene, params, geom, v_damp, v_slip_damp, v_slip_step, history):
    """contact.contact_force with the projected spring s and the normal force
    materialised once (optimization_barrier); otherwise the same arithmetic."""
    k_n, gamma_n = params.normal.k_n, params.normal.gamma_n
    pref = C.normal_prefactor(scene, geom)
    f_n = k_n * geom.overlap - gamma_n * geom.m_eff * v_damp
    if pref is not None:
        f_n = pref * f_n
    if scene.limit_damping:
        f_n = jnp.maximum(f_n, 0.0)
    f_n = jnp.where(geom.contact, f_n, 0.0)
    if not scene.friction:
        return C.ContactForce(f_n, None, None)
    tp = params.tangential
    n = geom.normal
    s = C.add(history, C.scale(params.dt, v_slip_step))
    s = C.sub(s, C.scale(C.dot(s, n), n))
    damp = C.scale(tp.gamma_t * geom.m_eff, v_slip_damp)
    if _MAT_PRED[0] is None:
        s, damp, f_n = lax.optimization_barrier((s, damp, f_n))
    else:
        s, damp, f_n = materialise((s, damp, f_n))
    f_t = C.scale(-1.0, C.add(C.scale(tp.k_t, s), damp))
    if pref is not None:
        f_t = C.scale(pref, f_t)
    f_t2 = C.dot(f_t, f_t)
    cap = tp.mu * jnp.abs(f_n)
    slipping = geom.contact & (f_t2 > cap * cap)
    f_t_mag = C.safe_sqrt(f_t2, slipping)
    ratio = jnp.where(slipping, cap / jnp.where(slipping, f_t_mag, 1.0), 1.0)
    k_t_safe = jnp.where(tp.k_t > 0, tp.k_t, 1.0)
    lever = C.scale(1.0 / k_t_safe, damp)
    s_cap = C.sub(C.scale(ratio, C.add(s, lever)), lever)
    s = tuple(jnp.where(slipping, sc, si) for sc, si in zip(s_cap, s))
    f_t = C.scale(ratio, f_t)
    f_t = tuple(jnp.where(geom.contact, c, 0.0) for c in f_t)
    s = tuple(jnp.where(geom.contact, c, 0.0) for c in s)
    return C.ContactForce(f_n, f_t, s)


def make(variant):
    """`variant`: tokens joined by '+', e.g. 'mat_s+lammps' (see the module docstring)."""
    tok = set(variant.split("+"))
    fr = "frictionless" not in tok
    rot = fr and "norot" not in tok
    integ = "lammps" if "lammps" in tok else "extrapolated"
    scene = jaxdem.Scene(box=(box[0], box[1], box[2] + 2.0), friction=fr, rotation=rot,
                         walls=(jaxdem.PlaneWall(),), integrator=integ)
    params = jaxdem.make_params(scene)
    state = jaxdem.init_state(scene, params, pos, 0.5, velocity=vel, angular_velocity=omega if rot else None)
    cf = orig_contact_force
    for name, fn_ in (("barrier", barrier_contact_force), ("s_barrier", contact_force_s_barrier),
                      ("both", contact_force_s_barrier), ("mat_s", contact_force_s_barrier),
                      ("mat_both", contact_force_s_barrier), ("mat_all", contact_force_mat_all)):
        if name in tok:
            cf = fn_
    F.C.contact_force = cf
    F._slip = orig_slip
    for name, fn_ in (("slip_barrier", barrier_slip), ("both", barrier_slip), ("mat_slip", mat_slip),
                      ("mat_both", mat_slip)):
        if name in tok:
            F._slip = fn_
    # runtime-true predicate for `materialise`: traced inside the step (dt > 0)
    orig_kick = I.kick

    def kick(scene_, params_, state_):
        _MAT_PRED[0] = params_.dt > 0 if any(t.startswith("mat") for t in tok) else None
        return orig_kick(scene_, params_, state_)

    I.kick = kick
    fn = jax.jit(lambda p, s: simulate.rollout(scene, p, s, args.steps)[0]).lower(params, state).compile()
    I.kick = orig_kick
    _MAT_PRED[0] = None
    F.C.contact_force = orig_contact_force
    F._slip = orig_slip
    return fn, params, state


fns = {v: make(v) for v in args.variants}
best = {v: float("inf") for v in args.variants}
best_any = {v: float("inf") for v in args.variants}
quiet_n = {v: 0 for v in args.variants}
for rep in range(args.reps):
    wait_for_quiet(max_wait_s=args.max_wait)
    for v, (fn, p, s) in fns.items():
        jax.block_until_ready(fn(p, s))  # warm
        m = LoadMeter()
        t = time.perf_counter()
        out = fn(p, s)
        jax.block_until_ready(out)
        dt = time.perf_counter() - t
        best_any[v] = min(best_any[v], dt)
        if m.foreign_cores() < 0.2:
            quiet_n[v] += 1
            best[v] = min(best[v], dt)
for v in args.variants:
    if not quiet_n[v]:
        best[v] = best_any[v]
ref = fns[args.variants[0]]
out_ref = ref[0](ref[1], ref[2])
print(f"N={args.n} {'float64' if args.x64 else 'float32'}, {args.steps} steps per call, best of {args.reps}")
for v in args.variants:
    print(f"  {v:13s} {args.n * args.steps / best[v] / 1e6:6.3f} M p-steps/s  ({1e3 * best[v] / args.steps:6.3f} ms/step;"
          f" quiet reps {quiet_n[v]}/{args.reps}){'' if quiet_n[v] else ' CONTENDED'}")
for v in ("barrier", "slip_barrier", "s_barrier", "both", "mat_slip", "mat_s", "mat_both", "mat_all"):
    if v in fns:
        o = fns[v][0](fns[v][1], fns[v][2])
        print(f"  {v} vs base: max |dx| =", float(jnp.max(jnp.abs(o.position - out_ref.position))),
              " max |dF| =", float(jnp.max(jnp.abs(o.force - out_ref.force))))
