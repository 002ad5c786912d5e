"""What accuracy costs in time (issue #4): error against a reference and wall time per
simulated tau for each of jaxdem's accuracy knobs, measured on one machine in one run.

Knobs (reference in brackets):
- dt = t_c/10 ... t_c/200 [closed form where there is one, else the finest dt]:
  e_n and t_c of a head-on Hooke binary collision (`jaxdem.scenes.collision.collide`, float64;
  closed forms t_c = pi/sqrt(k_n/m_eff - gamma_n^2/4), e_n = exp(-gamma_n t_c/2),
  m_eff = 1/2), both at dt = t_c/n (t_c/dt an integer: the favourable case of the
  sampled contact edges) and dt = t_c/(n + 1/2); relative total-energy drift of an
  undamped periodic gas (gamma_n = gamma_t = 0; frictionless, and frictional with
  mu = 1e3 so that nothing slides); a small chute's mean velocity <v_x> after a fixed
  simulated time from one settled state [finest dt], with the chaos floor: the same run
  at dt = 1e-4 with the grains moved by 1e-9 d.
- precision float32 vs float64 [float64]: the same observables, wall time per tau of
  the chute and of a settled 2000-grain pack, and overlap / normal-force errors of static
  touching pairs placed at increasing |x| [exact overlap].
- contact model [full model: Hooke + tangential history + rotation]: Hertz
  (normal="hertz"), no history (mu = 0: a frictionless scene), no rotation
  (Scene(rotation=False) with friction): wall time per tau on the settled 2000-grain pack,
  change of the chute's <v_x>, and the head-on e_n (Hooke vs Hertz).
- neighbour-list skin and extra_capacity on the flowing chute [skin 0, which rebuilds
  every step, and an all-pairs force evaluation]: wall time per tau against rebuilds per
  1000 steps; missed contacts counted at every step (all-pairs count of touching pairs
  minus the touching pairs in the list); end forces against all-pairs forces.
- gradients of the final kinetic energy of a small frictional periodic gas with respect
  to (k_n, gamma_n, mu): forward mode (jax.jacfwd), reverse mode (jax.grad) with and
  without `checkpoint=True` in `jaxdem.rollout`, against rollout length: run time and
  peak memory from the compiled executable's `memory_analysis()` (argument + output +
  temp buffers of XLA's buffer assignment; not the process RSS).
Also runs `jaxdem collide --dt ...` with and without --force to record the dt safety
check (warn above t_c/20, refuse above t_c/5).

Timing: wall time per simulated tau excludes compilation (the first, compiling chunk of
each run is not timed); before each timed run the script waits briefly (bounded) for
other processes to go quiet and records the cores they kept busy during the run
(experiments/harness.py) and the 1-min load average. float32 and float64 run in two
subprocesses (x64 switched on at process start for float64 only), float64 first.

Usage:
  python experiments/accuracy_cost.py           # default (its wall time is in the report)
  python experiments/accuracy_cost.py --full    # bigger chute and pack, longer runs
  python experiments/accuracy_cost.py --tiny    # smoke test (seconds of simulation, minutes of compilation)
  python experiments/accuracy_cost.py --from-json experiments/results/accuracy_cost.json   # re-render only
Writes experiments/results/accuracy_cost.{md,json} and accuracy_cost_<knob>.png.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from harness import (CACHE, QUIET, RESULTS, ROOT, QuietWait, library_note, machine_info, machine_lines,  # noqa: E402
                     table, write_json, write_text)

K_N, GAMMA_N, MU = 2e5, 50.0, 0.5
PACK = os.path.join(CACHE, "pack_N{n}_phi0.58_H20_seed0_settle15000.npz")

DEFAULT = dict(
    dt_divs=(10, 20, 50, 100, 200),
    chute=dict(lx=5.25, ly=5.25, height=6.0, theta=24.0, settle=60_000), chute_T=2.0, chute_chunk=1000,
    gas=dict(n=64, phi=0.3, T=0.5, chunk=500),
    pack_n=2000, pack_chunk=250, pack_chunks=3,
    skins=(0.02, 0.05, 0.1, 0.2, 0.4), skin_T=0.4, capacities=(0, 2, 8, 32),
    grad=dict(n=64, phi=0.35, lengths=(100, 300, 1000, 3000), reps=2),
    pair_x=(1.0, 10.0, 40.0, 100.0, 1000.0), pair_overlaps=(1e-5, 1e-4), pair_samples=32,
    max_wait=20.0, max_wait_case=2.0, slow_v=(1e-3, 1e-2, 1e-1), slow_steps=100,
)
FULL = dict(DEFAULT, chute=dict(lx=10.0, ly=10.0, height=10.0, theta=24.0, settle=100_000), chute_T=3.0,
            gas=dict(n=216, phi=0.3, T=2.0, chunk=500), pack_n=10000, pack_chunks=4, skin_T=1.0,
            capacities=(0, 2, 8, 32, 64), grad=dict(n=64, phi=0.35, lengths=(100, 300, 1000, 3000, 10000), reps=3),
            pair_samples=256, max_wait=180.0, max_wait_case=10.0)
TINY = dict(DEFAULT, dt_divs=(10, 50, 200), chute=dict(lx=4.5, ly=4.5, height=3.0, theta=24.0, settle=4000),
            chute_T=0.1, chute_chunk=200, gas=dict(n=64, phi=0.3, T=0.05, chunk=100), pack_chunk=20,
            pack_chunks=2, skins=(0.05, 0.2), skin_T=0.02, capacities=(0, 8), grad=dict(n=32, phi=0.35,
            lengths=(20, 60), reps=1), pair_samples=4, max_wait=2.0, max_wait_case=0.5)


def tc_closed(k_n, gamma_n, m_eff=0.5):
    return math.pi / math.sqrt(k_n / m_eff - gamma_n ** 2 / 4)


def en_closed(k_n, gamma_n, m_eff=0.5):
    return math.exp(-gamma_n * tc_closed(k_n, gamma_n, m_eff) / 2)


# ============================================================================ child (one dtype)


class Ctx:
    """What every measurement of a child needs: config, dtype, wait budget, results."""

    def __init__(self, cfg, dtype_name, tmp):
        import jax.numpy as jnp
        self.cfg, self.dtype_name, self.tmp = cfg, dtype_name, tmp
        self.dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
        self.waits = QuietWait(cfg["max_wait"], cfg["max_wait_case"])
        self.out = {}


def load_of(meter):
    return dict(other_cores=round(meter.foreign_cores(), 3), loadavg1=round(os.getloadavg()[0], 2))


def log(*a):
    print(*a, flush=True)


# ---------------------------------------------------------------------------- timing helper


def time_run(ctx, scene, params, state, chunk, n_chunks, observe=None, on_chunk=None):
    """Runs `chunk * n_chunks` steps with `jaxdem.run` from `state`; the first chunk
    (which compiles) is not timed. Per timed chunk: wall time (without `on_chunk`, the
    caller's measurement between chunks) and the cores other processes kept busy.
    Returns (final state, observations, info)."""
    import numpy as np
    import jaxdem as jd
    if n_chunks < 2:
        raise ValueError("need >= 2 chunks: the first one compiles and is not timed")
    chunk_s, loads = [], []
    meter = ctx.waits.meter()
    t_prev = [time.perf_counter()]
    t_first = [None]

    def cb(done, s, _obs):
        t = time.perf_counter()
        if t_first[0] is None:
            t_first[0] = t - t_prev[0]
        else:
            chunk_s.append(t - t_prev[0])
            loads.append(meter.foreign_cores())
        if on_chunk is not None:
            on_chunk(done, s)
        meter.start()
        t_prev[0] = time.perf_counter()

    final, obs, regrowths = jd.run(scene, params, state, chunk * n_chunks, chunk=chunk, observe=observe, progress=cb)
    dt = float(np.asarray(params.dt))
    c, ld = np.asarray(chunk_s), np.asarray(loads)
    quiet = ld < QUIET
    steps = chunk * len(c)
    info = dict(first_call_s=t_first[0], chunk_s=c.tolist(), chunk_other_cores=ld.tolist(), timed_steps=steps,
                sec_per_tau=float(c.sum() / (steps * dt)), sec_per_tau_best=float(c.min() / (chunk * dt)),
                sec_per_tau_quiet=float(c[quiet].sum() / (chunk * quiet.sum() * dt)) if quiet.any() else None,
                n_quiet=int(quiet.sum()), regrowths=regrowths, other_cores=round(float(ld.mean()), 3),
                loadavg1=round(os.getloadavg()[0], 2))
    return final, obs, info


# ---------------------------------------------------------------------------- collisions


def collisions(ctx):
    from jaxdem.scenes.collision import collide
    tc, en = tc_closed(K_N, GAMMA_N), en_closed(K_N, GAMMA_N)
    rows = []
    for n in ctx.cfg["dt_divs"]:
        grids = [("t_c/n", float(n))]
        if ctx.dtype_name == "float64":
            grids.append(("t_c/(n+1/2)", n + 0.5))
        for phase, div in grids:
            dt = tc / div
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                r = collide(k_n=K_N, gamma_n=GAMMA_N, mu=0.0, dt=dt)
            warned = [str(x.message) for x in w if "t_c/20" in str(x.message)]
            rows.append(dict(n=n, grid=phase, dt=dt, steps_per_contact=div, e_n=r["e_n"], t_c=r["t_c"],
                             e_n_err=abs(r["e_n"] - en) / en, t_c_err=abs(r["t_c"] - tc) / tc,
                             warned=bool(warned)))
            log(f"  collision {ctx.dtype_name} dt=t_c/{div:g}: e_n={r['e_n']:.6f} (err {rows[-1]['e_n_err']:.2e}) "
                f"t_c={r['t_c']:.6e} (err {rows[-1]['t_c_err']:.2e}){' [warned]' if warned else ''}")
    hertz = collide(model="hertz", k_n=K_N, gamma_n=GAMMA_N, mu=0.0, dt=1e-4)
    hooke = collide(model="hooke", k_n=K_N, gamma_n=GAMMA_N, mu=0.0, dt=1e-4)
    from jaxdem import validate as V
    ctx.out["validate"] = dict(WARN_DT_FRACTION=V.WARN_DT_FRACTION, MAX_DT_FRACTION=V.MAX_DT_FRACTION)
    ctx.out["collisions"] = dict(closed=dict(t_c=tc, e_n=en), rows=rows,
                                 model_e_n=dict(hooke=hooke["e_n"], hertz=hertz["e_n"], hooke_t_c=hooke["t_c"],
                                                hertz_t_c=hertz["t_c"], dt=1e-4, v_normal=1.0))


# ---------------------------------------------------------------------------- periodic gas


def gas_config(n, phi, seed, min_sep=1.02):
    """Random sequential addition of n unit grains in a periodic cube at packing fraction phi."""
    import numpy as np
    L = (n * math.pi / 6 / phi) ** (1 / 3)
    rng = np.random.default_rng(seed)
    pos = []
    while len(pos) < n:
        p = rng.uniform(0, L, 3)
        if pos:
            d = np.asarray(pos) - p
            d -= L * np.round(d / L)
            if np.min(np.sum(d * d, axis=1)) < min_sep ** 2:
                continue
        pos.append(p)
    vel = rng.normal(0.0, 1.0, (n, 3))
    vel -= vel.mean(axis=0)
    return np.asarray(pos), vel, L


def energy_drift(ctx):
    import functools

    import jax
    import numpy as np
    import jaxdem as jd
    from jaxdem import analysis as A
    g = ctx.cfg["gas"]
    pos, vel, L = gas_config(g["n"], g["phi"], seed=1)
    tc0 = math.pi / math.sqrt(K_N / 0.5)  # undamped
    rows = []
    variants = [("frictionless", False, 0.0), ("frictional mu=1e3", True, 1e3)]
    for name, friction, mu in variants:
        scene = jd.Scene(box=(L, L, L), boundary="periodic", friction=friction)
        energy = jax.jit(functools.partial(A.total_energy, scene))
        for n in ctx.cfg["dt_divs"]:
            # a fixed chunk length for every dt (one compilation per scene): dt = T / (a multiple of it)
            n_steps = g["chunk"] * max(2, round(g["T"] / (tc0 / n) / g["chunk"]))
            dt = g["T"] / n_steps
            params = jd.make_params(scene, k_n=K_N, gamma_n=0.0, gamma_t=0.0, mu=mu, dt=dt, gravity=(0, 0, 0),
                                    dtype=ctx.dtype)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                state = jd.init_state(scene, params, pos, 0.5, velocity=vel, dtype=ctx.dtype)
            e0 = float(energy(params, state))
            energies = []

            def record(done, s, energies=energies, energy=energy, params=params):
                energies.append(float(energy(params, s)))

            final, _, info = time_run(ctx, scene, params, state, g["chunk"], n_steps // g["chunk"], on_chunk=record)
            e = np.asarray(energies)
            rows.append(dict(variant=name, n=n, dt=dt, tc_over_dt=tc0 / dt, steps=n_steps, E0=e0, E_end=float(e[-1]),
                             drift=float((e[-1] - e0) / e0), max_dev=float(np.max(np.abs(e - e0)) / e0), **info))
            load = info
            log(f"  gas {ctx.dtype_name} {name} dt=t_c/{n}: drift {rows[-1]['drift']:+.3e} "
                f"(max |dE|/E {rows[-1]['max_dev']:.2e}), {rows[-1]['sec_per_tau']:.3f} s/tau, "
                f"other {load['other_cores']:.2f} cores")
    ctx.out["energy_drift"] = dict(n=g["n"], phi=g["phi"], box=L, T=g["T"], t_c_undamped=tc0, rows=rows)


# ---------------------------------------------------------------------------- chute


def build_chute(ctx):
    """Builds the chute (float64, dt = 1e-4) and pickles what the other runs start from."""
    import numpy as np
    from jaxdem.scenes import chute as CH
    c = ctx.cfg["chute"]
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ch = CH.build(CH.ChuteConfig(theta=c["theta"], height=c["height"], lx=c["lx"], ly=c["ly"]),
                      k_n=K_N, gamma_n=GAMMA_N, mu=MU, dt=1e-4, settle_steps=c["settle"])
    s = ch.state
    fr = np.asarray(s.frozen)
    v = np.asarray(s.velocity)[~fr]
    info = dict(build_s=time.perf_counter() - t0, settle_steps=ch.settle_steps, n_mobile=int((~fr).sum()),
                n_base=int(fr.sum()), ke_per_grain=float(0.5 * np.mean(np.sum(v * v, 1))),
                box=list(ch.scene.box), config=dataclasses.asdict(ch.config))
    saved = dict(scene=ch.scene, config=ch.config, z_base=ch.z_base, settle_steps=ch.settle_steps,
                 x=np.asarray(s.position), v=np.asarray(s.velocity), w=np.asarray(s.angular_velocity),
                 r=np.asarray(s.radius), m=np.asarray(s.mass), frozen=fr, history=np.asarray(s.history),
                 idx=np.asarray(s.neighbor.idx))
    with open(os.path.join(ctx.tmp, "chute.pkl"), "wb") as f:
        pickle.dump(saved, f)
    log(f"  chute built in {info['build_s']:.0f} s: {info['n_mobile']} mobile + {info['n_base']} base grains, "
        f"settled {info['settle_steps']} steps, KE/grain {info['ke_per_grain']:.2e}")
    ctx.out["chute_build"] = info


def load_chute(ctx, variant="full", dt=1e-4, perturb=0.0):
    """The saved settled chute in this child's dtype, as `variant` of the contact model,
    tilted; tangential history carried over by partner id."""
    import jax.numpy as jnp
    import numpy as np
    import jaxdem as jd
    from jaxdem.scenes import chute as CH
    from jaxdem.engine import neighbors as nb
    from jaxdem.engine.rollout import initial_forces
    with open(os.path.join(ctx.tmp, "chute.pkl"), "rb") as f:
        sv = pickle.load(f)
    scene = sv["scene"]
    if variant == "hertz":
        scene = scene.replace(normal="hertz")
    elif variant == "no_history":
        scene = scene.replace(friction=False, rotation=False)
    elif variant == "no_rotation":
        scene = scene.replace(rotation=False)
    params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, mu=MU, dt=dt,
                            gravity=np.asarray(CH.gravity(sv["config"].theta)), dtype=ctx.dtype)
    x = sv["x"].copy()
    if perturb:
        mob = ~sv["frozen"]
        x[mob] += perturb * np.random.default_rng(7).normal(size=(int(mob.sum()), 3))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state = jd.init_state(scene, params, x, sv["r"], mass=sv["m"], velocity=sv["v"],
                              angular_velocity=sv["w"] if scene.rotation else None, frozen=sv["frozen"],
                              dtype=ctx.dtype)
    if scene.friction:
        hist = nb.remap_history(jnp.asarray(sv["idx"]), state.neighbor.idx, jnp.asarray(sv["history"], ctx.dtype))
        state = initial_forces(scene, params, state.replace(history=hist))
    return CH.Chute(sv["config"], scene, params, state, sv["z_base"], sv["settle_steps"])


def chute_run(ctx, chute, dt, label):
    """The chute for chute_T tau at about dt: n_steps is a multiple of the fixed chunk
    length (one compilation per scene for every dt), dt = chute_T / n_steps. <v_x> of
    the mobile grains after every chunk (`jaxdem.analysis.bulk_series`, as `run_chute`
    samples it) and at the end; wall time per tau without the first chunk."""
    import jax.numpy as jnp
    from jaxdem import analysis as M
    T, c = ctx.cfg["chute_T"], ctx.cfg["chute_chunk"]
    n_steps = c * max(2, round(T / dt / c))
    dt_eff = T / n_steps
    params = chute.params.replace(dt=jnp.asarray(dt_eff, chute.params.dt.dtype))
    area = chute.config.lx * chute.config.ly
    series = []
    final, _, info = time_run(ctx, chute.scene, params, chute.state, c, n_steps // c,
                              on_chunk=lambda done, s: series.append(float(M.bulk_series(s, area)["mean_vx"])))
    n_mobile = int((~chute.state.frozen).sum())
    out = dict(label=label, dt=dt_eff, tc_over_dt=tc_closed(K_N, GAMMA_N) / dt_eff, steps=n_steps, mean_vx=series[-1],
               mean_vx_series=series, n_mobile=n_mobile, **info)
    log(f"  chute {ctx.dtype_name} {label} dt={dt_eff:.4g}: <v_x>(T) = {out['mean_vx']:.6f}, "
        f"{out['sec_per_tau']:.2f} s/tau (best chunk {out['sec_per_tau_best']:.2f}), "
        f"other {out['other_cores']:.2f} cores")
    return out, final


def chute_dt(ctx):
    """The dt series from one settled state; the run at dt = 1e-4 (t_c/49.7, the default)
    is also the reference of the other knobs. Returns its final (flowing) state."""
    tc = tc_closed(K_N, GAMMA_N)
    base = load_chute(ctx)
    rows, flowing = [], None
    for n in ctx.cfg["dt_divs"]:
        r, final = chute_run(ctx, base, tc / n, f"t_c/{n}")
        r["n"] = n
        rows.append(r)
        if abs(r["dt"] - 1e-4) < 1e-12:
            ctx.out["chute_ref"], flowing = r, final
    ctx.out["chute_dt"] = rows
    return flowing


def chute_reference(ctx):
    """The dt = 1e-4 run of the full model (if chute_dt did not make it) and, in float64,
    the chaos floor: the same run with the mobile grains moved by ~1e-9 d."""
    flowing = None
    if "chute_ref" not in ctx.out:
        ctx.out["chute_ref"], flowing = chute_run(ctx, load_chute(ctx), 1e-4, "full dt=1e-4")
    if ctx.dtype_name == "float64":
        ctx.out["chute_floor"], _ = chute_run(ctx, load_chute(ctx, perturb=1e-9), 1e-4, "perturbed 1e-9 d")
    return flowing


def chute_models(ctx):
    rows = []
    for variant in ("hertz", "no_history", "no_rotation"):
        r, _ = chute_run(ctx, load_chute(ctx, variant), 1e-4, variant)
        r["variant"] = variant
        rows.append(r)
    ctx.out["chute_models"] = rows


# ---------------------------------------------------------------------------- pack (model cost)


def pack_models(ctx):
    import numpy as np
    import jaxdem as jd
    n = ctx.cfg["pack_n"]
    path = PACK.format(n=n)
    if os.path.exists(path):
        z = np.load(path)
        pos, vel, omega, box = z["position"], z["velocity"], z["angular_velocity"], tuple(float(b) for b in z["box"])
        src = os.path.relpath(path, ROOT)
    else:  # not cached: an unsettled FIRE pack, not written to the cache
        from jaxdem.scenes.packing import random_pack
        pos, box, _ = random_pack(n, 0.58, 20.0, 0)
        vel = omega = np.zeros_like(pos)
        src = "random_pack (unsettled; no LAMMPS-settled cache)"
    rows = []
    for variant in ("full", "hertz", "no_history", "no_rotation"):
        friction = variant != "no_history"
        rotation = variant in ("full", "hertz")
        scene = jd.Scene(box=(box[0], box[1], box[2] + 2.0), boundary="periodic_xy",
                         normal="hertz" if variant == "hertz" else "hooke", friction=friction, rotation=rotation,
                         walls=(jd.PlaneWall((0.0, 0.0, 1.0)),))
        params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, mu=MU, dt=1e-4, dtype=ctx.dtype)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state = jd.init_state(scene, params, pos, 0.5, velocity=vel, angular_velocity=omega if rotation else None,
                                  dtype=ctx.dtype)
        _, _, info = time_run(ctx, scene, params, state, ctx.cfg["pack_chunk"], ctx.cfg["pack_chunks"])
        info.update(variant=variant, n=n, psteps_per_s=n / (info["sec_per_tau"] * 1e-4))
        rows.append(info)
        log(f"  pack N={n} {ctx.dtype_name} {variant}: {info['sec_per_tau']:.2f} s/tau "
            f"({info['psteps_per_s'] / 1e6:.3f} M p-steps/s), other {info['other_cores']:.2f} cores")
    ctx.out["pack_models"] = dict(source=src, rows=rows)


# ---------------------------------------------------------------------------- skin / capacity


def contact_check_fn(scene, n):
    """observe(state) -> (touching pairs missing from the list, sum of the list's
    reference positions over mobile grains: changes exactly when the list is rebuilt)."""
    import jax.numpy as jnp
    from jaxdem.engine.space import make_space
    disp, _ = make_space(scene.box, scene.periodic)

    def observe(s):
        x, r, mob = s.position, s.radius, ~s.frozen
        d = disp(x[:, None, :], x[None, :, :])
        pair = (mob[:, None] | mob[None, :]) & ~jnp.eye(n, dtype=bool)
        rs = r[:, None] + r[None, :]
        brute = jnp.sum(pair & (jnp.sum(d * d, -1) < rs * rs))
        idx = s.neighbor.idx
        j = jnp.minimum(idx, n - 1)
        dl = disp(x[:, None, :], x[j])
        rl = r[:, None] + r[j]
        listed = jnp.sum((idx < n) & (j != jnp.arange(n)[:, None]) & (mob[:, None] | mob[j])
                         & (jnp.sum(dl * dl, -1) < rl * rl))
        ref = jnp.sum(jnp.where(mob[:, None], s.neighbor.reference_position, 0.0))
        return brute - listed, ref
    return observe


def with_list(scene, state, extra_capacity=2):
    """state with a fresh neighbour list for `scene` (history carried by partner id)."""
    from jaxdem.engine import neighbors as nb
    new = nb.allocate(scene, state.position, extra_capacity=extra_capacity)
    hist = None if state.history is None else nb.remap_history(state.neighbor.idx, new.idx, state.history)
    return state.replace(neighbor=new, history=hist)


def all_pairs_force_diff(scene, params, state):
    """max |F_list - F_all_pairs| / max |F_all_pairs| at the state (same kinematics, dt = 0)."""
    import jax.numpy as jnp
    import numpy as np
    from jaxdem.engine import neighbors as nb
    from jaxdem.engine.forces import kinematics, total_forces
    ap_scene = scene.replace(neighbor_method="all_pairs", skin=0.0)
    ap = nb.allocate(ap_scene, state.position, extra_capacity=0)
    hist_ap = None if state.history is None else nb.remap_history(state.neighbor.idx, ap.idx, state.history)
    kin = kinematics(state.position, state.velocity, state.velocity, state.angular_velocity,
                     state.angular_velocity, state.radius, state.mass, state.frozen)
    p0 = params.replace(dt=jnp.zeros_like(params.dt))
    f_list = np.asarray(total_forces(scene, p0, kin, state.neighbor, state.history, state.wall_history).force)
    f_ap = np.asarray(total_forces(scene, p0, kin, ap, hist_ap, state.wall_history).force)
    mob = ~np.asarray(state.frozen)
    scale = np.max(np.abs(f_ap)[mob])
    return float(np.max(np.abs(f_list - f_ap)[mob]) / (scale if scale > 0 else 1.0))


def skin_capacity(ctx, flowing):
    """Skin and capacity on the flowing chute (`flowing`: its state after chute_T tau)."""
    import numpy as np
    base = load_chute(ctx)
    params = base.params
    n = flowing.position.shape[0]
    n_steps = max(10, int(round(ctx.cfg["skin_T"] / 1e-4)))
    n_chunks = max(2, min(5, n_steps // 1000))
    chunk = n_steps // n_chunks
    rows, finals = [], {}
    for skin in (0.0,) + tuple(ctx.cfg["skins"]):
        scene = base.scene.replace(skin=skin)
        state = with_list(scene, flowing)
        observe = contact_check_fn(scene, n)
        import jaxdem as jd
        t0 = time.perf_counter()
        _, (missed, ref), reg = jd.run(scene, params, state, chunk * n_chunks, chunk=chunk, observe=observe)
        check_s = time.perf_counter() - t0
        missed, ref = np.asarray(missed), np.asarray(ref)
        mobile = ~np.asarray(state.frozen)[:, None]
        ref0 = float(np.sum(np.where(mobile, np.asarray(state.neighbor.reference_position), 0)))
        rebuilds = int(np.count_nonzero(np.diff(np.concatenate([[ref0], ref])) != 0))
        final, _, info = time_run(ctx, scene, params, state, chunk, n_chunks)
        finals[skin] = np.asarray(final.position)
        info.update(skin=skin, K=int(state.neighbor.idx.shape[1]), K_end=int(final.neighbor.idx.shape[1]),
                    rebuilds=rebuilds, rebuilds_per_1000=1000.0 * rebuilds / (chunk * n_chunks),
                    missed_max=int(missed.max()), missed_steps=int(np.count_nonzero(missed)),
                    force_diff_vs_all_pairs=all_pairs_force_diff(scene, params, final), check_run_s=check_s,
                    check_regrowths=reg)
        rows.append(info)
        log(f"  skin {skin:g}: K={info['K']}, {info['rebuilds_per_1000']:.1f} rebuilds/1000 steps, "
            f"{info['sec_per_tau']:.2f} s/tau, missed max {info['missed_max']}, "
            f"|dF|/F vs all-pairs {info['force_diff_vs_all_pairs']:.1e}, other {info['other_cores']:.2f} cores")
    box = np.asarray(base.scene.box)
    per = np.asarray(base.scene.periodic)
    for r in rows:
        d = finals[r["skin"]] - finals[0.0]
        d = np.where(per, d - box * np.round(d / box), d)
        r["max_dx_vs_skin0"] = float(np.max(np.abs(d)))
    cap_rows = []
    for extra in ctx.cfg["capacities"]:
        scene = base.scene  # skin 0.1
        state = with_list(scene, flowing, extra_capacity=extra)
        final, _, info = time_run(ctx, scene, params, state, chunk, n_chunks)
        info.update(extra_capacity=extra, K=int(state.neighbor.idx.shape[1]), K_end=int(final.neighbor.idx.shape[1]),
                    mean_listed=float(np.mean(np.sum(np.asarray(state.neighbor.idx) < n, axis=1))))
        cap_rows.append(info)
        log(f"  extra_capacity {extra}: K={info['K']} -> {info['K_end']}, regrowths {info['regrowths']}, "
            f"{info['sec_per_tau']:.2f} s/tau, other {info['other_cores']:.2f} cores")
    ctx.out["skin"] = dict(steps=chunk * n_chunks, dt=1e-4, rows=rows)
    ctx.out["capacity"] = dict(steps=chunk * n_chunks, skin=base.scene.skin, rows=cap_rows)


# ---------------------------------------------------------------------------- gradients


def gradients(ctx):
    import jax
    import jax.numpy as jnp
    import numpy as np
    import jaxdem as jd
    g = ctx.cfg["grad"]
    pos, vel, L = gas_config(g["n"], g["phi"], seed=2, min_sep=1.0005)
    vel = 2.0 * vel
    scene = jd.Scene(box=(L, L, L), boundary="periodic", friction=True, neighbor_method="all_pairs")
    dt = 1e-4
    params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, mu=MU, dt=dt, gravity=(0, 0, 0), dtype=ctx.dtype)
    state = jd.init_state(scene, params, pos, 0.5, velocity=vel, dtype=ctx.dtype)
    theta = jnp.asarray([K_N, GAMMA_N, MU], ctx.dtype)

    def loss(th, n_steps, ckpt):
        p = params.replace(normal=jd.NormalParams(th[0], th[1]),
                           tangential=jd.TangentialParams(params.tangential.k_t, params.tangential.gamma_t, th[2]))
        final, _ = jd.rollout(scene, p, state, n_steps, checkpoint=ckpt)
        return 0.5 * jnp.sum(final.mass[:, None] * final.velocity ** 2)

    modes = {"primal": lambda ns: (lambda th: loss(th, ns, False)),
             "forward (jacfwd)": lambda ns: jax.jacfwd(lambda th: loss(th, ns, False)),
             "reverse (grad)": lambda ns: jax.grad(lambda th: loss(th, ns, False)),
             "reverse + checkpoint": lambda ns: jax.grad(lambda th: loss(th, ns, True))}
    rows = []
    for ns in g["lengths"]:
        grads = {}
        for mode, make in modes.items():
            t0 = time.perf_counter()
            compiled = jax.jit(make(ns)).lower(theta).compile()
            compile_s = time.perf_counter() - t0
            mem = compiled.memory_analysis()
            peak = int(mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
                       - getattr(mem, "alias_size_in_bytes", 0))
            jax.block_until_ready(compiled(theta))  # warm-up
            meter = ctx.waits.meter()
            times = []
            for _ in range(g["reps"]):
                t = time.perf_counter()
                val = jax.block_until_ready(compiled(theta))
                times.append(time.perf_counter() - t)
            load = load_of(meter)
            val = np.asarray(val, dtype=float)
            if mode != "primal":
                grads[mode] = val
            rows.append(dict(mode=mode, steps=ns, compile_s=compile_s, run_s=float(np.median(times)),
                             run_s_all=times, sec_per_tau=float(np.median(times)) / (ns * dt),
                             peak_bytes=peak, temp_bytes=int(mem.temp_size_in_bytes),
                             value=val.tolist(), **load))
            log(f"  grad {mode:22s} {ns:5d} steps: {rows[-1]['run_s']:.3f} s (compile {compile_s:.1f} s), "
                f"peak {peak / 2**20:.1f} MiB, other {load['other_cores']:.2f} cores")
        ref = grads["reverse (grad)"]
        scale = max(float(np.max(np.abs(ref))), 1e-300)
        for r in rows:
            if r["steps"] == ns and r["mode"] in grads:
                r["rel_diff_vs_reverse"] = float(np.max(np.abs(np.asarray(r["value"]) - ref)) / scale)
    ctx.out["gradients"] = dict(n=g["n"], phi=g["phi"], box=L, dt=dt, rows=rows,
                                memory="compiled.memory_analysis(): argument + output + temp - alias bytes")


# ---------------------------------------------------------------------------- static pairs at large |x|


def pair_precision(ctx):
    """Static touching pairs along x at |x| ~ X (random sub-d offsets), normal force from
    the engine (init_state's initial forces) against the exact k_n delta."""
    import numpy as np
    import jaxdem as jd
    m = ctx.cfg["pair_samples"]
    rng = np.random.default_rng(3)
    rows = []
    for X in ctx.cfg["pair_x"]:
        for delta in ctx.cfg["pair_overlaps"]:
            u = rng.uniform(0.0, 1.0, m)
            x0 = X + u
            x1 = x0 + 1.0 - delta
            pos = np.zeros((2 * m, 3))
            pos[0::2, 0], pos[1::2, 0] = x0, x1
            pos[0::2, 1] = pos[1::2, 1] = 3.0 * np.arange(m)
            exact = 1.0 - (x1 - x0)  # the exact overlap of the float64 inputs
            scene = jd.Scene(box=(4 * X + 10, 3.0 * m + 10, 10.0), boundary="free", friction=False,
                             neighbor_method="all_pairs")
            params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, gravity=(0, 0, 0), dtype=ctx.dtype)
            state = jd.init_state(scene, params, pos, 0.5, dtype=ctx.dtype)
            xs = np.asarray(state.position, dtype=np.float64)
            ov = 1.0 - (xs[1::2, 0] - xs[0::2, 0])
            f = -np.asarray(state.force, dtype=np.float64)[0::2, 0]
            e_ov = np.abs(ov - exact) / exact
            e_f = np.abs(f - K_N * exact) / (K_N * exact)
            rows.append(dict(x=X, overlap=delta, spacing=float(np.spacing(np.asarray(X + 1.0, ctx.dtype))),
                             overlap_err_max=float(e_ov.max()), overlap_err_rms=float(np.sqrt(np.mean(e_ov ** 2))),
                             force_err_max=float(e_f.max()), force_err_rms=float(np.sqrt(np.mean(e_f ** 2)))))
            log(f"  pair {ctx.dtype_name} |x|={X:g} delta={delta:g}: overlap err max {e_ov.max():.2e}, "
                f"force err max {e_f.max():.2e}")
    # slow motion: free grains at |x| ~ X moving along x at speed v, no contacts: the
    # velocity the position update actually realises over slow_steps steps of dt = 1e-4
    slow = []
    vs = ctx.cfg["slow_v"]
    k = 8
    for X in ctx.cfg["pair_x"]:
        pos = np.zeros((k * len(vs), 3))
        pos[:, 0] = X + rng.uniform(0.0, 1.0, len(pos))
        pos[:, 1] = 3.0 * np.arange(len(pos))
        vel = np.zeros_like(pos)
        vel[:, 0] = np.repeat(vs, k)
        scene = jd.Scene(box=(4 * X + 10, 3.0 * len(pos) + 10, 10.0), boundary="free", friction=False,
                         neighbor_method="all_pairs")
        params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, gravity=(0, 0, 0), dt=1e-4, dtype=ctx.dtype)
        state = jd.init_state(scene, params, pos, 0.5, velocity=vel, dtype=ctx.dtype)
        final, _, _ = jd.run(scene, params, state, ctx.cfg["slow_steps"], chunk=ctx.cfg["slow_steps"])
        x0 = np.asarray(state.position, dtype=np.float64)[:, 0]
        x1 = np.asarray(final.position, dtype=np.float64)[:, 0]
        v_eff = (x1 - x0) / (ctx.cfg["slow_steps"] * 1e-4)
        for i, v in enumerate(vs):
            e = np.abs(v_eff[i * k:(i + 1) * k] - v) / v
            slow.append(dict(x=X, v=v, vel_err_max=float(e.max()), vel_err_mean=float(e.mean())))
        log(f"  slow motion {ctx.dtype_name} |x|={X:g}: realised-velocity error (max over grains) " +
            ", ".join(f"v={r['v']:g}: {r['vel_err_max']:.1e}" for r in slow[-len(vs):]))
    ctx.out["pair_precision"] = dict(samples=m, rows=rows, slow=slow, slow_steps=ctx.cfg["slow_steps"], slow_dt=1e-4)


def child_main(args):
    if args.dtype == "float64":
        import jax
        jax.config.update("jax_enable_x64", True)
    cfg = FULL if args.full else TINY if args.tiny else DEFAULT
    ctx = Ctx(cfg, args.dtype, args.tmp)
    t0 = time.perf_counter()
    f64 = args.dtype == "float64"
    state = {}

    def dt_series(c):
        state["flowing"] = chute_dt(c)

    def reference(c):
        flowing = chute_reference(c)
        state["flowing"] = state.get("flowing") or flowing

    sections = ([("chute build", build_chute)] if f64 else []) + [
        ("collisions", collisions), ("pair precision", pair_precision), ("energy drift", energy_drift)]
    if f64:
        sections += [("chute dt", dt_series)]
    sections += [("chute reference", reference)]
    if f64:
        sections += [("chute models", chute_models), ("skin / capacity", lambda c: skin_capacity(c, state["flowing"]))]
    sections += [("pack models", pack_models)]
    if f64:
        sections += [("gradients", gradients)]
    times = {}
    for name, fn in sections:
        t = time.perf_counter()
        log(f"[{args.dtype}] {name} (t = {t - t0:.0f} s)")
        fn(ctx)
        times[name] = time.perf_counter() - t
    ctx.out["section_s"] = times
    ctx.out["child_s"] = time.perf_counter() - t0
    ctx.out["waited_s"] = ctx.waits.waited_s
    write_json(os.path.join(args.tmp, f"res_{args.dtype}.json"), ctx.out)


# ============================================================================ parent


def cli_checks():
    """`jaxdem collide --dt ...` with and without --force: exit status, warning, result."""
    exe = shutil.which("jaxdem") or os.path.join(os.path.dirname(sys.executable), "jaxdem")
    tc = tc_closed(K_N, GAMMA_N)
    out = []
    for dt, force in ((4e-4, False), (2e-3, False), (2e-3, True)):
        cmd = [exe, "collide", "--dt", f"{dt:g}", "--json"] + (["--force"] if force else [])
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        err = [ln.strip() for ln in p.stderr.splitlines() if ln.strip()]
        msg = next((ln for ln in err if "dt =" in ln or "Error" in ln), err[-1] if err else "")
        last = p.stdout.strip().splitlines()[-1] if p.stdout.strip() else ""
        try:
            res = json.loads(last)
        except ValueError:
            res = None
        out.append(dict(cmd="jaxdem collide --dt %g --json%s" % (dt, " --force" if force else ""), dt=dt,
                        dt_over_tc=dt / tc, rc=p.returncode, message=msg[:400],
                        e_n=None if res is None else res.get("e_n"), t_c=None if res is None else res.get("t_c")))
        log(f"  {out[-1]['cmd']}: rc {p.returncode}; {msg[:160]}")
    return out


def fmt(x, p=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{p}g}" if abs(x) < 1e4 else f"{x:.{p}e}"


def load_str(r):
    return f"{r['other_cores']:.2f} / {r['loadavg1']:.1f}"


def cost_str(r):
    """mean s/tau over the timed chunks [fastest chunk]"""
    return f"{r['sec_per_tau']:.3g} [{r['sec_per_tau_best']:.3g}]"


def rel(a, b):
    return abs(a - b) / abs(b)


def chute_floor(f64):
    return rel(f64["chute_floor"]["mean_vx"], f64["chute_ref"]["mean_vx"])


ACCURACY = dict(second_order=2e-4, e_n=2.5e-3)  # targets behind the dt recommendation (stated in the report)


def recommendations(R):
    """Defaults recommended from the measurements, with their reasons (text)."""
    import numpy as np
    rec = {}
    f64, f32 = R["float64"], R.get("float32")
    tc = tc_closed(K_N, GAMMA_N)
    floor = chute_floor(f64)
    T_gas = f64["energy_drift"]["T"]
    # ---- dt
    col = {(r["n"], r["grid"]): r for r in f64["collisions"]["rows"]}
    ns = sorted({r["n"] for r in f64["collisions"]["rows"]})
    en_worst = {n: max(col[(n, g)]["e_n_err"] for g in ("t_c/n", "t_c/(n+1/2)") if (n, g) in col) for n in ns}
    tc_worst = {n: max(col[(n, g)]["t_c_err"] for g in ("t_c/n", "t_c/(n+1/2)") if (n, g) in col) for n in ns}
    warned = {n: any(col[(n, g)]["warned"] for g in ("t_c/n", "t_c/(n+1/2)") if (n, g) in col) for n in ns}
    drift = {r["n"]: abs(r["drift"]) for r in f64["energy_drift"]["rows"] if r["variant"] == "frictionless"}
    chute = {r["n"]: r for r in f64["chute_dt"]}
    ref = f64["chute_dt"][-1]
    cerr = [rel(r["mean_vx"], ref["mean_vx"]) for r in f64["chute_dt"][:-1]]
    ok = [n for n in ns if tc_worst[n] <= ACCURACY["second_order"] and drift[n] <= ACCURACY["second_order"]
          and en_worst[n] <= ACCURACY["e_n"] and not warned[n]]
    n_rec = ok[0] if ok else max(ns)
    off = [n * col[(n, "t_c/(n+1/2)")]["e_n_err"] for n in ns if n >= 20 and (n, "t_c/(n+1/2)") in col]
    coarser = [n for n in ns if n < n_rec]
    alt = ""
    if coarser:
        m = coarser[-1]
        alt = (f" t_c/{m} costs {chute[m]['sec_per_tau_best'] / chute[n_rec]['sec_per_tau_best']:.2f}x as much per tau "
               f"with e_n error {en_worst[m]:.2%}, t_c error {tc_worst[m]:.2%} and energy drift {drift[m]:.1e} per "
               f"{T_gas:g} tau{' (and triggers the t_c/20 warning)' if warned[m] else ''}: acceptable for production "
               "flow runs whose observables are noise-limited, not for calibration against e_n or t_c.")
    rec["dt"] = (
        f"keep dt = t_c/{n_rec} ({chute[n_rec]['dt']:.3g} for the reference grain; the default 1e-4 is "
        f"t_c/{tc / 1e-4:.1f}): "
        f"the coarsest measured step with the second-order errors (t_c, undamped energy drift per {T_gas:g} tau) "
        f"<= {ACCURACY['second_order']:g} and the e_n error <= {ACCURACY['e_n']:.2%} on either grid, without the dt "
        f"warning (here: t_c {tc_worst[n_rec]:.1e}, drift {drift[n_rec]:.1e}, e_n {en_worst[n_rec]:.1e}). t_c and the "
        "energy drift fall as dt^2; e_n does not: off the t_c/n grid it carries the first-order sawtooth error "
        f"~{np.mean(off):.2f}/n (n = t_c/dt; measured {', '.join(f'{x:.2f}' for x in off)} x 1/n for n >= 20), "
        "so a smaller dt buys e_n accuracy only slowly - contact_edges='window' (README) is the remedy there, not dt."
        + alt + f" The chute's <v_x>(T) resolves no dt effect: the dt runs differ from the finest by up to "
        f"{max(cerr):.1e}, {'comparable to' if max(cerr) <= 1.5 * floor else 'above'} the {floor:.1e} that a 1e-9 d "
        "perturbation of the start alone produces (the onset of flow from rest is chaotic); resolving dt there needs "
        "an ensemble of starts or a longer, steady run. Cost is proportional to 1/dt.")
    # ---- precision
    if f32:
        pk = {(d, r["variant"]): r for d in ("float32", "float64") for r in R[d]["pack_models"]["rows"]}
        sp_full = pk[("float64", "full")]["sec_per_tau_best"] / pk[("float32", "full")]["sec_per_tau_best"]
        sp_free = pk[("float64", "no_history")]["sec_per_tau_best"] / pk[("float32", "no_history")]["sec_per_tau_best"]
        pack_load = [pk[(d, v)]["other_cores"] for d in ("float32", "float64") for v in ("full", "no_history")]
        p0 = min(R["cfg"]["pair_overlaps"])
        pp = {r["x"]: r for r in f32["pair_precision"]["rows"] if r["overlap"] == p0}
        p1 = {r["x"]: r for r in f32["pair_precision"]["rows"] if r["overlap"] == max(R["cfg"]["pair_overlaps"])}
        sl = {(r["x"], r["v"]): r for r in f32["pair_precision"]["slow"]}
        v_mid = sorted(R["cfg"]["slow_v"])[len(R["cfg"]["slow_v"]) // 2]
        d32 = rel(f32["chute_ref"]["mean_vx"], f64["chute_ref"]["mean_vx"])
        xs = list(R["cfg"]["pair_x"])
        c32 = {r["n"]: r for r in f32["collisions"]["rows"] if r["grid"] == "t_c/n"}
        c64 = {r["n"]: r for r in f64["collisions"]["rows"] if r["grid"] == "t_c/n"}
        g32 = {r["n"]: abs(r["drift"]) for r in f32["energy_drift"]["rows"] if r["variant"] == "frictionless"}
        t32 = {n: c32[n]["t_c_err"] for n in c32}
        n_best = min(t32, key=t32.get)
        bench = ""
        bpath = os.path.join(RESULTS, "bench_step.json")
        if os.path.exists(bpath):
            try:
                with open(bpath) as f:
                    bj = {(r["n"], r["model"], r["dtype"]): r["psteps_per_s"] for r in json.load(f)["jaxdem"]}
                n_b = R["cfg"]["pack_n"]
                bench = (f"; experiments/results/bench_step.md, quiet machine: "
                         f"{bj[(n_b, 'history', 'float32')] / bj[(n_b, 'history', 'float64')]:.2f}x / "
                         f"{bj[(n_b, 'frictionless', 'float32')] / bj[(n_b, 'frictionless', 'float64')]:.2f}x")
            except (KeyError, ValueError, OSError):
                bench = ""
        rec["precision"] = (
            f"float32 stays the default for flow runs: float64 costs {sp_full:.2f}x (with history) / {sp_free:.2f}x "
            f"(frictionless) the float32 time on the N = {R['cfg']['pack_n']} pack (fastest chunks, both at "
            f"{min(pack_load):.1f}-{max(pack_load):.1f} cores of other load{bench}), and the chute's <v_x> differs "
            f"by {d32:.1e}: " + (f"inside the chaos floor {floor:.1e}. " if d32 <= floor else
                                 f"{d32 / floor:.1f}x the chaos floor {floor:.1e}, a 1e-9 d perturbation's; float32 "
                                 "rounds every step by far more than that, so one run does not separate a bias from "
                                 "chaos. ")
            + "Use float64 (or compensated float32: experiments/results/precision_gradients.md) for calibration and "
            "gradients, for dt below ~t_c/50, for large boxes and for slow or arrested "
            "grains: float32 resolves positions only to ulp(|x|) (|x| < L along periodic axes), and it shows in two "
            "ways. (1) The position increment dt v is rounded every step: a grain at "
            f"{v_mid:g} d/tau realises its velocity with error " + ", ".join(
                f"{sl[(x, v_mid)]['vel_err_max']:.0%}" for x in xs) + f" at |x| ~ {', '.join(f'{x:g}' for x in xs)} d "
            "(dt = 1e-4), so float32 needs dt v >> ulp(|x|) (at |x| ~ 20 d: v >> 0.02 d/tau), and refining dt makes it "
            f"worse: float32's collision t_c error is smallest at t_c/{n_best} ({t32[n_best]:.1e}) and grows to "
            f"{t32[max(t32)]:.1e} at t_c/{max(t32)} (float64: {c64[max(c64)]['t_c_err']:.1e}), and its undamped energy "
            f"drift stays at ~{np.median([g32[n] for n in g32 if n >= 50]):.0e} per {T_gas:g} tau from t_c/50 on "
            "while float64's keeps falling as dt^2. (2) The overlap, hence the force, is a difference of positions: a "
            f"static pair with overlap {p0:g} d (the reference grain under gravity: mg/k_n = 5e-6 d per grain of load) "
            "has its normal force off by up to " + ", ".join(f"{pp[x]['force_err_max']:.0%}" for x in xs)
            + f" at the same |x| ({max(R['cfg']['pair_overlaps']):g} d: " + ", ".join(f"{p1[x]['force_err_max']:.1%}"
                                                                               for x in xs)
            + "); the 50k-grain benchmark box is 47.5 d wide. The remedy that would keep float32 for large boxes is "
            "positions stored relative to a local origin (per cell or tile, re-based at list rebuilds) or several "
            "smaller periodic boxes - measured here, not implemented.")
    # ---- model
    pk = {r["variant"]: r for r in (f32 or f64)["pack_models"]["rows"]}
    cm = {r["variant"]: r for r in f64["chute_models"]}
    full = f64["chute_ref"]["mean_vx"]
    parts = []
    for v, name in (("hertz", "Hertz"), ("no_history", "no history (mu = 0)"), ("no_rotation", "no rotation")):
        ch = (cm[v]["mean_vx"] - full) / abs(full)
        parts.append(f"{name}: {pk[v]['sec_per_tau_best'] / pk['full']['sec_per_tau_best']:.2f}x the cost, <v_x> "
                     f"{ch:+.0%} ({abs(ch) / floor if floor > 0 else float('inf'):.1f}x the chaos floor)")
    rec["model"] = ("keep the full model (Hooke + history + rotation) as the default. None of the alternatives is a "
                    "cheaper approximation of it; each is a different material and moves the chute's <v_x> beyond "
                    f"the chaos floor ({floor:.0%}): " + "; ".join(parts)
                    + f" (pack, {'float32' if f32 else 'float64'}, "
                    "fastest chunks). Without rotation the frictional pile does not flow at all at this angle "
                    f"(<v_x>(T) = {cm['no_rotation']['mean_vx']:.4f}): grains that cannot roll lock; dropping rotation "
                    "is not a speed knob for frictional flows. Hertz's head-on e_n at "
                    f"v = 1 is {f64['collisions']['model_e_n']['hertz']:.3f} vs "
                    f"{f64['collisions']['model_e_n']['hooke']:.3f} "
                    "with the same k_n, gamma_n: choose it for the physics, then calibrate gamma_n.")
    # ---- skin
    sk = [r for r in f64["skin"]["rows"] if r["skin"] > 0]
    s0 = f64["skin"]["rows"][0]
    missed = sum(r["missed_max"] for r in f64["skin"]["rows"])
    best = min(sk, key=lambda r: r["sec_per_tau_best"])
    cur = next((r for r in sk if abs(r["skin"] - 0.1) < 1e-12), None)
    step_cost = min(r["sec_per_tau_best"] for r in sk)
    caps = f64["capacity"]["rows"]
    kk = np.asarray([r["K"] for r in caps], float)
    cc = np.asarray([r["sec_per_tau_best"] for r in caps], float)
    slope, icpt = np.polyfit(kk, cc, 1)
    cap_costs = ", ".join(f"{x:.3g}" for x in cc)
    rec["skin"] = (
        f"{'no' if missed == 0 else missed} missed contacts at any skin (all-pairs check after every step) and end "
        f"forces equal to all-pairs forces to {max(r['force_diff_vs_all_pairs'] for r in f64['skin']['rows']):.0e}: "
        "the skin is a pure cost knob. On the flowing chute skin "
        f"{best['skin']:g} was fastest ({best['sec_per_tau_best']:.3g} s/tau, K {best['K']}, "
        f"{best['rebuilds_per_1000']:.1f} rebuilds/1000 steps)" +
        (f", the default 0.1 {cur['sec_per_tau_best'] / best['sec_per_tau_best']:.2f}x that (K {cur['K']}, "
         f"{cur['rebuilds_per_1000']:.1f} rebuilds/1000)" if cur else "") +
        f"; rebuilding every step (skin 0) costs {s0['sec_per_tau_best'] / step_cost:.0f}x, i.e. one rebuild ~"
        f"{s0['sec_per_tau_best'] / step_cost - 1:.0f} steps. The per-step cost is set by the slot count K: with "
        f"extra_capacity 0/2/8/32 (K {', '.join(str(r['K']) for r in caps)}) it was "
        f"{cap_costs} s/tau: about proportional to K (+{slope / (slope * kk[0] + icpt):.0%} of the K = {int(kk[0])} "
        f"cost per extra slot; 1/K = {1 / kk[0]:.0%}): padded slots cost as much as real ones, and K is set by the "
        f"most crowded grain (mean listed {caps[0]['mean_listed']:.1f} of K {caps[0]['K']} at extra_capacity 0). So: "
        "the skin trades rebuilds against slots and its best value moves with the grains' speed and the host "
        f"({best['skin']:g} on this chute, this run); keep extra_capacity "
        "small (0-2: `run` regrows on overflow, which re-runs one chunk and recompiles once) - never large.")
    # ---- gradient
    gr = f64["gradients"]["rows"]
    lengths = sorted({r["steps"] for r in gr})
    n_max = lengths[-1]
    g = {r["mode"]: r for r in gr if r["steps"] == n_max}
    per_step = {m: (g[m]["peak_bytes"] - min(r["peak_bytes"] for r in gr if r["mode"] == m)) /
                (n_max - min(r["steps"] for r in gr)) for m in g}
    pr = g["primal"]["run_s"]
    ck, rv, fw = g["reverse + checkpoint"], g["reverse (grad)"], g["forward (jacfwd)"]
    rec["gradient"] = (
        f"reverse mode with checkpoint=True. At {n_max} steps (3 parameters): reverse + checkpoint "
        f"{ck['run_s'] / pr:.1f}x the primal time and {ck['peak_bytes'] / 2**20:.0f} MiB "
        f"({per_step['reverse + checkpoint'] / 1024:.0f} KiB per step); plain reverse {rv['run_s'] / pr:.1f}x and "
        f"{rv['peak_bytes'] / 2**20:.0f} MiB ({per_step['reverse (grad)'] / 1024:.0f} KiB per step) - checkpointing "
        f"is {rv['run_s'] / ck['run_s']:.1f}x faster here as well as {rv['peak_bytes'] / ck['peak_bytes']:.0f}x "
        "smaller (recomputing a step is cheaper than storing and re-reading every residual); forward mode (jacfwd) "
        f"{fw['run_s'] / pr:.1f}x with constant {fw['peak_bytes'] / 2**20:.1f} MiB, its cost growing with the number "
        "of parameters: the choice when memory is the limit (long rollouts, large N) and the parameters are few. All "
        "modes agree to round-off grown by the dynamics (rel diff column). Timings were taken at "
        f"{min(r['other_cores'] for r in gr):.1f}-{max(r['other_cores'] for r in gr):.1f} cores of other load and are "
        f"noisy at {lengths[0]}-{lengths[1]} steps; the memory figures are exact (static buffer assignment).")
    return rec


def make_report(R, machine, run, total_s, cli, notes):
    import numpy as np
    f64, f32 = R["float64"], R.get("float32", {})
    tc, en = tc_closed(K_N, GAMMA_N), en_closed(K_N, GAMMA_N)
    L = ["# What accuracy costs in time (issue #4)", ""]
    run = {"full": "--full", "tiny": "--tiny"}.get(run, "default")
    L.append(f"Produced by `python experiments/accuracy_cost.py{'' if run == 'default' else ' ' + run}` "
             f"({run} run) in **{total_s / 60:.1f} min** wall time on this machine "
             f"(float64 child {f64.get('child_s', 0) / 60:.1f} min, float32 child "
             f"{f32.get('child_s', 0) / 60:.1f} min; "
             f"waiting for quiet {f64.get('waited_s', 0) + f32.get('waited_s', 0):.0f} s).")
    timed = []
    for res in (f64, f32):
        for key in ("chute_dt", "chute_models"):
            timed += res.get(key, [])
        timed += [res[k] for k in ("chute_ref", "chute_floor") if k in res]
        timed += res.get("energy_drift", {}).get("rows", []) + res.get("pack_models", {}).get("rows", [])
        timed += res.get("skin", {}).get("rows", []) + res.get("capacity", {}).get("rows", [])
        timed += res.get("gradients", {}).get("rows", [])
    oc = np.asarray([r["other_cores"] for r in timed])
    la = np.asarray([r["loadavg1"] for r in timed])
    L.append(f"Load during the {len(timed)} timed runs: other processes kept a median {np.median(oc):.2f} cores busy "
             f"(quartiles {np.percentile(oc, 25):.2f}-{np.percentile(oc, 75):.2f}, max {oc.max():.2f}) of the 2; 1-min "
             f"load average {la.min():.1f}-{la.max():.1f}. Every table gives the load of each timing next to it. "
             "Section wall times (s, compilation included): " + "; ".join(
                 f"{d} " + ", ".join(f"{k} {v:.0f}" for k, v in R[d].get("section_s", {}).items())
                 for d in ("float64", "float32") if d in R) + ".")
    L.append("")
    L += machine_lines(machine)
    L.append("- **time per tau** = wall seconds per simulated tau (d = m = g = 1), compilation excluded: the first "
             "(compiling) chunk of every run is not timed. **load** = cores other processes kept busy during that "
             "timed run (experiments/harness.py) / 1-min load average at its end. The machine is shared "
             "(2 cores): timings are contended wherever the other load is above ~0.2 cores, and comparable only "
             "within a table at similar load.")
    L.append("- material: Silbert reference grain k_n = 2e5, gamma_n = 50, k_t = 2/7 k_n, gamma_t = 0, mu = 0.5; "
             f"closed form (m_eff = 1/2) t_c = {tc:.6e} tau, e_n = {en:.6f}; integrator 'extrapolated', "
             "contact_edges 'sampled' (the defaults)")
    cb = f64["chute_build"]
    c = cb["config"]
    L.append(f"- chute: ChuteConfig(lx={c['lx']}, ly={c['ly']}, height={c['height']}, theta={c['theta']}, rough base): "
             f"{cb['n_mobile']} mobile + {cb['n_base']} frozen base grains, built once (float64, dt = 1e-4; "
             f"{cb['settle_steps']} settling steps, KE/grain at the end {cb['ke_per_grain']:.1e}, "
             f"{cb['build_s']:.0f} s), tilted, then run for T = {R['cfg']['chute_T']:g} tau from that state "
             f"(tangential history carried over) with `jaxdem.run` in chunks of {R['cfg']['chute_chunk']} steps; "
             "observable <v_x>(T) = mean x-velocity of the mobile grains at the end (`jaxdem.analysis.bulk_series`, "
             "what `run_chute` samples)")
    L.append("")

    # ---- dt
    L += ["## Time step", ""]
    L.append("Binary collision (head-on, v = 1, float64, `collide(mu=0)`): relative error against the closed form, on "
             "the grid dt = t_c/n (t_c/dt an integer) and dt = t_c/(n + 1/2). Energy drift: periodic gas of "
             f"{f64['energy_drift']['n']} grains at phi = {f64['energy_drift']['phi']}, random velocities (rms 1 d/tau "
             f"per component), gamma_n = gamma_t = 0, relative change of total energy (kinetic + rotational + normal "
             f"and tangential spring) after {f64['energy_drift']['T']:g} tau, at dt near t_c0/n (undamped "
             f"t_c0 = {f64['energy_drift']['t_c_undamped']:.4e}; gas and chute run a whole number of fixed-length "
             "chunks, "
             "so their dt is rounded: actual t_c/dt listed). Chute: error of <v_x>(T) against the finest dt. "
             "s/tau: mean over the timed chunks [fastest chunk].")
    L.append("")
    rows, cells = f64["collisions"]["rows"], []
    drift = {(r["variant"], r["n"]): r for r in f64["energy_drift"]["rows"]}
    ref = f64["chute_dt"][-1]
    for ch in f64["chute_dt"]:
        n = ch["n"]
        a = [r for r in rows if r["n"] == n]
        e = "; ".join(f"{r['e_n_err']:.1e}" for r in a)
        t = "; ".join(f"{r['t_c_err']:.1e}" for r in a)
        w = "yes" if any(r["warned"] for r in a) else "no"
        d0, d1 = drift[("frictionless", n)], drift[("frictional mu=1e3", n)]
        err = rel(ch["mean_vx"], ref["mean_vx"])
        cells.append([n, e, t, w, f"{d0['tc_over_dt']:.1f}", f"{d0['drift']:+.1e}", f"{d1['drift']:+.1e}",
                      cost_str(d0), f"{ch['dt']:.3g} ({ch['tc_over_dt']:.1f})", f"{ch['mean_vx']:.5f}",
                      "ref" if ch is ref else f"{err:.1e}", cost_str(ch), load_str(ch)])
    L += table(["n", "collision e_n err: t_c/n; t_c/(n+1/2)", "collision t_c err: t_c/n; t_c/(n+1/2)", "dt warning",
                "gas t_c0/dt", "energy drift frictionless", "energy drift mu=1e3", "gas s/tau [best]",
                "chute dt (t_c/dt)", "chute <v_x>(T)", "chute err vs finest", "chute s/tau [best]", "load (chute)"],
               cells)
    fl = f64["chute_floor"]
    floor = abs(fl["mean_vx"] - f64["chute_ref"]["mean_vx"]) / abs(f64["chute_ref"]["mean_vx"])
    L.append("")
    L.append(f"Chaos floor of the chute observable: at dt = 1e-4, moving every mobile grain by ~1e-9 d changes "
             f"<v_x>(T) by {floor:.1e} (relative; {f64['chute_ref']['mean_vx']:.6f} -> {fl['mean_vx']:.6f}): chute "
             "differences below this are not resolved by one run.")
    L.append("")

    # ---- precision
    L += ["## Precision: float32 vs float64", ""]
    if f32:
        cells = []
        for n in R["cfg"]["dt_divs"]:
            a64 = [r for r in f64["collisions"]["rows"] if r["n"] == n]
            a32 = [r for r in f32["collisions"]["rows"] if r["n"] == n]
            cells.append([f"e_n err, t_c err at t_c/{n} (both grids, worst)",
                          f"{max(r['e_n_err'] for r in a64):.1e}, {max(r['t_c_err'] for r in a64):.1e}",
                          f"{max(r['e_n_err'] for r in a32):.1e}, {max(r['t_c_err'] for r in a32):.1e}",
                          "vs closed form"])
        d32 = {(r["variant"], r["n"]): r for r in f32["energy_drift"]["rows"]}
        for n in R["cfg"]["dt_divs"]:
            cells.append([f"energy drift frictionless / mu=1e3 at t_c/{n}",
                          f"{drift[('frictionless', n)]['drift']:+.1e} / "
                          f"{drift[('frictional mu=1e3', n)]['drift']:+.1e}",
                          f"{d32[('frictionless', n)]['drift']:+.1e} / {d32[('frictional mu=1e3', n)]['drift']:+.1e}",
                          f"after {f64['energy_drift']['T']:g} tau"])
        r64, r32 = f64["chute_ref"], f32["chute_ref"]
        cells.append(["chute <v_x>(T) at dt = 1e-4", f"{r64['mean_vx']:.6f}", f"{r32['mean_vx']:.6f}",
                      f"relative difference {abs(r32['mean_vx'] - r64['mean_vx']) / abs(r64['mean_vx']):.1e} "
                      f"(chaos floor {floor:.1e})"])
        cells.append(["chute s/tau (load)", f"{cost_str(r64)} ({load_str(r64)})", f"{cost_str(r32)} ({load_str(r32)})",
                      f"{R['float64']['chute_ref']['n_mobile']} mobile grains"])
        p64 = {r["variant"]: r for r in f64["pack_models"]["rows"]}
        p32 = {r["variant"]: r for r in f32["pack_models"]["rows"]}
        for vname in ("full", "no_history"):
            cells.append([f"pack N={R['cfg']['pack_n']} {vname} s/tau (load)",
                          f"{cost_str(p64[vname])} ({load_str(p64[vname])})",
                          f"{cost_str(p32[vname])} ({load_str(p32[vname])})",
                          f"{p64[vname]['psteps_per_s'] / 1e6:.2f} vs {p32[vname]['psteps_per_s'] / 1e6:.2f} "
                          "M p-steps/s"])
        L += table(["observable", "float64", "float32", "note"], cells)
        L.append("")
        L.append(f"Static touching pairs along x at |x| ~ X (X + U(0,1) d, {f32['pair_precision']['samples']} pairs "
                 "each), overlap and normal force from the engine (`init_state`'s initial forces) against the exact "
                 "overlap of the float64 inputs; max relative error over the pairs (float32 ulp spacing at X + 1):")
        L.append("")
        pp64 = {(r["x"], r["overlap"]): r for r in f64["pair_precision"]["rows"]}
        pp32 = {(r["x"], r["overlap"]): r for r in f32["pair_precision"]["rows"]}
        cells = []
        for X in R["cfg"]["pair_x"]:
            row = [f"{X:g}", f"{pp32[(X, R['cfg']['pair_overlaps'][0])]['spacing']:.1e}"]
            for dl in R["cfg"]["pair_overlaps"]:
                a, b = pp32[(X, dl)], pp64[(X, dl)]
                row += [f"{a['overlap_err_max']:.1e} / {a['force_err_max']:.1e}",
                        f"{b['overlap_err_max']:.1e} / {b['force_err_max']:.1e}"]
            cells.append(row)
        L += table(["X (d)", "f32 spacing", "overlap 1e-5: f32 overlap / force err", "f64",
                    "overlap 1e-4: f32 overlap / force err", "f64"], cells)
        L.append("")
        pp = f32["pair_precision"]
        L.append(f"Slow motion at |x| ~ X: free grains (no contacts, no gravity) moving along x at speed v for "
                 f"{pp['slow_steps']} steps of dt = {pp['slow_dt']:g}; relative error of the velocity the position "
                 "update realises, (x_end - x_start) / (steps dt), max over 8 grains. Each step adds dt v to x; in "
                 "float32 an increment below half an ulp of x is lost.")
        L.append("")
        vs = R["cfg"]["slow_v"]
        s64 = {(r["x"], r["v"]): r for r in f64["pair_precision"]["slow"]}
        s32 = {(r["x"], r["v"]): r for r in f32["pair_precision"]["slow"]}
        L += table(["X (d)"] + [h for v in vs for h in (f"v = {v:g}: f32", "f64")],
                   [[f"{X:g}"] + [f"{s[(X, v)]['vel_err_max']:.1e}" for v in vs for s in (s32, s64)]
                    for X in R["cfg"]["pair_x"]])
        L.append("")

    # ---- model
    L += ["## Contact model", ""]
    pk = {r["variant"]: r for r in f64["pack_models"]["rows"]}
    pk32 = {r["variant"]: r for r in f32["pack_models"]["rows"]} if f32 else {}
    cm = {r["variant"]: r for r in f64["chute_models"]}
    full = f64["chute_ref"]
    L.append(f"Cost on the settled N = {R['cfg']['pack_n']} pack ({f64['pack_models']['source']}; x,y-periodic, floor, "
             "gravity, dt = 1e-4) in float32 (the library default) and float64; change of the chute's <v_x>(T) "
             f"(float64, dt = 1e-4) against the full model (chaos floor {floor:.1e}).")
    L.append("")
    me, cells = f64["collisions"]["model_e_n"], []
    for vname, label in (("full", "full: Hooke + history + rotation"), ("hertz", "Hertz + history + rotation"),
                         ("no_history", "Hooke, no history (mu = 0)"), ("no_rotation", "Hooke + history, no rotation")):
        c = full if vname == "full" else cm[vname]
        ch = "ref" if vname == "full" else f"{(c['mean_vx'] - full['mean_vx']) / abs(full['mean_vx']):+.1e}"
        e = me["hertz"] if vname == "hertz" else me["hooke"]
        p32s = f"{cost_str(pk32[vname])} ({load_str(pk32[vname])})" if pk32 else "-"
        cells.append([label, p32s, f"{cost_str(pk[vname])} ({load_str(pk[vname])})", f"{c['mean_vx']:.5f}", ch,
                      cost_str(c), f"{e:.4f}"])
    L += table(["model", "pack s/tau f32 (load)", "pack s/tau f64 (load)", "chute <v_x>(T)", "change vs full",
                "chute s/tau f64", "e_n head-on (v=1, dt=1e-4)"], cells)
    L.append("")

    # ---- skin
    sk = f64["skin"]
    L += ["## Neighbour-list skin and capacity", ""]
    L.append(f"Flowing chute (float64, the state after the dt = 1e-4 reference run), {sk['steps']} steps "
             f"({sk['steps'] * 1e-4:g} tau) per setting from the same state. missed: touching pairs (both grains, at "
             "least one mobile) found by an all-pairs search but absent from the list, counted after every step "
             "(max over steps). dF/F: max |F_list - F_all-pairs| / max |F_all-pairs| over mobile grains at the end "
             "(same kinematics, dt = 0). dx vs skin 0: max |x - x_skin0| of the end positions against the skin-0 "
             "run (rebuild every step): only summation "
             "order differs, so this is round-off grown by the dynamics.")
    L.append("")
    L += table(["skin (d)", "K slots", "rebuilds /1000 steps", "s/tau [best] (load)", "missed (max, steps)",
                "dF/F vs all-pairs", "dx vs skin 0 (d)"],
               [[f"{r['skin']:g}", r["K"], f"{r['rebuilds_per_1000']:.1f}", f"{cost_str(r)} ({load_str(r)})",
                 f"{r['missed_max']}, {r['missed_steps']}", f"{r['force_diff_vs_all_pairs']:.1e}",
                 f"{r['max_dx_vs_skin0']:.1e}"] for r in sk["rows"]])
    L.append("")
    L.append(f"extra_capacity at skin {f64['capacity']['skin']:g} (neighbour slots beyond the measured maximum; "
             "`jaxdem.run` grows the list by 1.5x and re-runs the chunk on overflow):")
    L.append("")
    L += table(["extra_capacity", "K at start -> end", "mean listed", "regrowths", "s/tau (load)"],
               [[r["extra_capacity"], f"{r['K']} -> {r['K_end']}", f"{r['mean_listed']:.1f}", r["regrowths"],
                 f"{cost_str(r)} ({load_str(r)})"] for r in f64["capacity"]["rows"]])
    L.append("")

    # ---- gradients
    gr = f64["gradients"]
    L += ["## Gradients", ""]
    L.append(f"d(final kinetic energy)/d(k_n, gamma_n, mu) of a frictional periodic gas ({gr['n']} grains, phi = "
             f"{gr['phi']}, random velocities rms 2 d/tau, float64, dt = {gr['dt']:g}). Peak memory: "
             f"{gr['memory']} (XLA's static buffer assignment of the compiled executable, not a measured RSS). "
             "checkpoint=True does nothing for forward mode (no residuals), so it is not listed there. "
             "rel diff: max |g - g_reverse| / max |g_reverse|.")
    L.append("")
    L += table(["steps", "mode", "run s (compile s)", "s per simulated tau", "peak MiB", "rel diff vs reverse", "load"],
               [[r["steps"], r["mode"], f"{r['run_s']:.3f} ({r['compile_s']:.1f})", f"{r['sec_per_tau']:.2f}",
                 f"{r['peak_bytes'] / 2**20:.2f}",
                 "-" if r.get("rel_diff_vs_reverse") is None else f"{r['rel_diff_vs_reverse']:.1e}", load_str(r)]
                for r in gr["rows"]])
    last = [r for r in gr["rows"] if r["steps"] == max(R["cfg"]["grad"]["lengths"])]
    L.append("")
    L.append("Gradient at the longest rollout: " + "; ".join(
        f"{r['mode']}: {np.array2string(np.asarray(r['value']), precision=4)}" for r in last if r["mode"] != "primal"))
    L.append("")

    # ---- dt safety check
    L += ["## dt safety check (jaxdem/validate.py, `jaxdem collide`)", ""]
    vd = f64.get("validate", {})
    L.append(f"jaxdem.validate: WARN_DT_FRACTION = 1/{1 / vd.get('WARN_DT_FRACTION', float('nan')):g} (warning above), "
             f"MAX_DT_FRACTION = 1/{1 / vd.get('MAX_DT_FRACTION', float('nan')):g} (refusal above, unless force_dt / "
             "--force); in-process, `collide` warned at "
             + ", ".join(sorted({f"t_c/{r['steps_per_contact']:g}" for r in f64["collisions"]["rows"] if r["warned"]}))
             + " and at no finer step of the dt table. The CLI, run as a subprocess:")
    L.append("")
    L += table(["command", "dt / t_c", "exit", "message", "e_n"],
               [[f"`{c['cmd']}`", f"1/{1 / c['dt_over_tc']:.1f}", c["rc"], c["message"][:400].replace("|", "/"),
                 fmt(c["e_n"], 4)] for c in cli])
    L.append("")

    # ---- recommendations
    L += ["## Recommended defaults", ""]
    for k, v in R["recommendations"].items():
        L.append(f"- **{k}**: {v}")
    L.append("")
    if notes:
        L += ["## Notes", ""] + [f"- {x}" for x in notes] + [""]
    return "\n".join(L)


def plots(R, stem):
    """One log-log figure per knob (cost axis: the fastest timed chunk, the least contended)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    f64, f32 = R["float64"], R.get("float32")
    floor = chute_floor(f64)
    tiny = 1e-17
    figs = []

    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    def save(fig, name, fixed_ticks=()):
        """Writes the figure; log axes get readable ticks (1, 2, 5 x 10^k, no minor labels)
        unless they are in `fixed_ticks` (ticks the plot set itself)."""
        for ax in fig.axes:
            for axis, scale in ((ax.xaxis, ax.get_xscale()), (ax.yaxis, ax.get_yscale())):
                if scale == "log":
                    lo, hi = sorted(ax.get_xlim() if axis is ax.xaxis else ax.get_ylim())
                    if hi / lo < 1e3 and axis not in fixed_ticks:
                        axis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
                        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
                    axis.set_minor_formatter(NullFormatter())
        fig.tight_layout()
        figs.append(f"{stem}_{name}.png")
        fig.savefig(figs[-1], dpi=120)
        plt.close(fig)

    # dt
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    ns = [r["n"] for r in f64["chute_dt"]]
    x = [r["sec_per_tau_best"] for r in f64["chute_dt"]]
    for grid, mk in (("t_c/n", "o"), ("t_c/(n+1/2)", "s")):
        rows = {r["n"]: r for r in f64["collisions"]["rows"] if r["grid"] == grid}
        ax.plot(x, [max(rows[n]["e_n_err"], tiny) for n in ns], mk + "-", label=f"collision e_n, dt = {grid}")
        ax.plot(x, [max(rows[n]["t_c_err"], tiny) for n in ns], mk + "--", label=f"collision t_c, dt = {grid}")
    for var, mk in (("frictionless", "^"), ("frictional mu=1e3", "v")):
        d = {r["n"]: r for r in f64["energy_drift"]["rows"] if r["variant"] == var}
        ax.plot(x, [max(abs(d[n]["drift"]), tiny) for n in ns], mk + ":", label=f"|energy drift| gas, {var}")
    ref = f64["chute_dt"][-1]
    ax.plot(x[:-1], [max(rel(r["mean_vx"], ref["mean_vx"]), tiny) for r in f64["chute_dt"][:-1]],
            "D-", color="k", label="chute <v_x>(T) vs finest dt")
    ax.axhline(floor, color="k", lw=0.8, ls=":", label="chute chaos floor (1e-9 d perturbation)")
    for n, xi in zip(ns, x, strict=True):
        ax.text(xi, 0.97, f"t_c/{n}", transform=ax.get_xaxis_transform(), rotation=90, fontsize=7, va="top")
    ax.set(xscale="log", yscale="log", xlabel="chute wall time per simulated tau (s, float64, fastest chunk)",
           ylabel="relative error", title="time step dt (Pareto: error vs cost)")
    ax.legend(fontsize=6, loc="lower left")
    save(fig, "dt")

    # precision
    if f32:
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.8))
        n_mid = min(R["cfg"]["dt_divs"], key=lambda n: abs(n - 50))
        p0 = min(R["cfg"]["pair_overlaps"])
        cost = {}
        for d, res in (("float64", f64), ("float32", f32)):
            cost[d] = {r["variant"]: r["sec_per_tau_best"] for r in res["pack_models"]["rows"]}["full"]
        obs = {}
        for d, res in (("float64", f64), ("float32", f32)):
            c = next(r for r in res["collisions"]["rows"] if r["n"] == n_mid and r["grid"] == "t_c/n")
            g = next(r for r in res["energy_drift"]["rows"] if r["n"] == n_mid and r["variant"] == "frictionless")
            pp = [r for r in res["pair_precision"]["rows"] if r["overlap"] == p0 and r["x"] >= 40]
            obs.setdefault(f"collision e_n err (t_c/{n_mid})", {})[d] = c["e_n_err"]
            obs.setdefault(f"collision t_c err (t_c/{n_mid})", {})[d] = c["t_c_err"]
            obs.setdefault(f"|energy drift| gas (t_c/{n_mid})", {})[d] = abs(g["drift"])
            if pp:
                key = f"pair force err, |x| = {pp[0]['x']:g} d, overlap {p0:g}"
                obs.setdefault(key, {})[d] = pp[0]["force_err_max"]
        obs["chute <v_x>(T) vs float64"] = {"float64": floor, "float32": rel(f32["chute_ref"]["mean_vx"],
                                                                             f64["chute_ref"]["mean_vx"])}
        for name, v in obs.items():
            a1.plot([cost["float32"], cost["float64"]], [max(v["float32"], tiny), max(v["float64"], tiny)], "o-",
                    label=name)
        a1.set(xscale="log", yscale="log", xlabel=f"pack N={R['cfg']['pack_n']} s/tau, full model (fastest chunk)",
               ylabel="relative error (float64 chute point: chaos floor)", title="precision: error vs cost")
        a1.set_xscale("log")
        a1.set_xlim(min(cost.values()) / 1.15, max(cost.values()) * 1.15)
        a1.set_xticks(sorted(cost.values()))
        a1.set_xticklabels([f"{v:.3g}\n{d}" for d, v in sorted(cost.items(), key=lambda kv: kv[1])])
        a1.legend(fontsize=6, loc="center left")
        for d, res, mk in (("float64", f64, "o"), ("float32", f32, "s")):
            for dl in R["cfg"]["pair_overlaps"]:
                rows = [r for r in res["pair_precision"]["rows"] if r["overlap"] == dl]
                a2.plot([r["x"] for r in rows], [max(r["force_err_max"], tiny) for r in rows], mk + "-",
                        label=f"static pair force err, {d}, overlap {dl:g}")
            for v in R["cfg"]["slow_v"]:
                rows = [r for r in res["pair_precision"]["slow"] if r["v"] == v]
                a2.plot([r["x"] for r in rows], [max(r["vel_err_max"], tiny) for r in rows], mk + ":",
                        label=f"realised velocity err, {d}, v = {v:g}")
        a2.set(xscale="log", yscale="log", xlabel="|x| (d)", ylabel="max relative error",
               title="position resolution at large |x|")
        a2.legend(fontsize=6)
        save(fig, "precision", fixed_ticks=(a1.xaxis,))

    # model
    fig, ax = plt.subplots(figsize=(6, 4.5))
    pk = {r["variant"]: r for r in (f32 or f64)["pack_models"]["rows"]}
    full = f64["chute_ref"]["mean_vx"]
    for r in f64["chute_models"]:
        err = max(rel(r["mean_vx"], full), tiny)
        ax.plot([pk[r["variant"]]["sec_per_tau_best"]], [err], "o")
        ax.annotate(r["variant"], (pk[r["variant"]]["sec_per_tau_best"], err), fontsize=8)
    ax.plot([pk["full"]["sec_per_tau_best"]], [max(floor, tiny)], "k*", ms=10)
    ax.annotate("full (ref.,\nat chaos floor)", (pk["full"]["sec_per_tau_best"], max(floor, tiny)), fontsize=8)
    ax.axhline(max(floor, tiny), color="k", lw=0.8, ls=":")
    xs_m = [r["sec_per_tau_best"] for r in pk.values()]
    ax.set_xlim(min(xs_m) / 1.5, max(xs_m) * 2.0)
    ax.set(xscale="log", yscale="log",
           xlabel=f"pack N={R['cfg']['pack_n']} s/tau ({'float32' if f32 else 'float64'}, fastest chunk)",
           ylabel="|change of chute <v_x>(T)| vs full model", title="contact model")
    save(fig, "model")

    # skin
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4.5))
    sk = f64["skin"]["rows"]
    a1.plot([r["sec_per_tau_best"] for r in sk], [max(r["force_diff_vs_all_pairs"], tiny) for r in sk], "o")
    for r in sk:
        a1.annotate(f"skin {r['skin']:g}, missed {r['missed_max']}",
                    (r["sec_per_tau_best"], max(r["force_diff_vs_all_pairs"], tiny)), fontsize=7)
    a1.set(xscale="log", yscale="log", xlabel="chute s/tau (float64, fastest chunk)",
           ylabel="max |dF| / max |F| vs all-pairs (end state)", title="skin: error vs cost")
    a2.plot([max(r["rebuilds_per_1000"], 0.1) for r in sk], [r["sec_per_tau_best"] for r in sk], "o-")
    for r in sk:
        a2.annotate(f"{r['skin']:g}", (max(r["rebuilds_per_1000"], 0.1), r["sec_per_tau_best"]), fontsize=8)
    for r in f64["capacity"]["rows"]:
        a2.axhline(r["sec_per_tau_best"], lw=0.6, ls=":", color="gray")
        a2.text(0.02, r["sec_per_tau_best"], f"extra_capacity {r['extra_capacity']} (K {r['K']})", fontsize=6,
                transform=a2.get_yaxis_transform(), color="gray")
    a2.set(xscale="log", yscale="log", xlabel="rebuilds per 1000 steps", ylabel="s/tau (fastest chunk)",
           title="cost vs rebuild frequency (labels: skin)")
    save(fig, "skin")

    # gradient
    fig, ax = plt.subplots(figsize=(6, 4.5))
    gr = f64["gradients"]["rows"]
    for mode, mk in (("primal", "x"), ("forward (jacfwd)", "o"), ("reverse (grad)", "s"),
                     ("reverse + checkpoint", "^")):
        rows = [r for r in gr if r["mode"] == mode]
        ax.plot([r["run_s"] for r in rows], [r["peak_bytes"] / 2**20 for r in rows], mk + "-", label=mode)
        for r in rows:
            ax.annotate(str(r["steps"]), (r["run_s"], r["peak_bytes"] / 2**20), fontsize=7)
    ax.set(xscale="log", yscale="log", xlabel="run time (s); labels: rollout steps",
           ylabel="peak memory (MiB, memory_analysis)", title="gradients: memory vs time (all modes agree)")
    ax.legend(fontsize=7)
    save(fig, "gradient")
    return figs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--full", action="store_true", help="bigger chute and pack, longer runs")
    ap.add_argument("--tiny", action="store_true", help="smoke test")
    ap.add_argument("--out", default=os.path.join(RESULTS, "accuracy_cost.md"))
    ap.add_argument("--from-json", default=None,
                    help="rewrite the report and figures from an earlier run's JSON (no measurement)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--dtype", default="float64", help=argparse.SUPPRESS)
    ap.add_argument("--tmp", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child_main(args)
    if args.from_json:
        with open(args.from_json) as f:
            d = json.load(f)
        return write_outputs(args.out, d["results"], d["machine"], d["run"], d["total_s"], d["notes"])
    t_start = time.perf_counter()
    machine = machine_info()
    log(f"machine: {machine['cpu']}, {machine['cores']} cores; {machine['date']}; load {machine['loadavg_start']}")
    cfg = FULL if args.full else TINY if args.tiny else DEFAULT
    tmp = tempfile.mkdtemp(prefix="accuracy_cost_")
    notes = []
    log("dt safety check (CLI):")
    cli = cli_checks()
    R = {"cfg": cfg}
    for dtype in ("float64", "float32"):
        log(f"{dtype} (subprocess):")
        cmd = [sys.executable, os.path.abspath(__file__), "--child", "--dtype", dtype, "--tmp", tmp]
        cmd += ["--full"] if args.full else ["--tiny"] if args.tiny else []
        p = subprocess.run(cmd)
        out = os.path.join(tmp, f"res_{dtype}.json")
        if p.returncode != 0 or not os.path.exists(out):
            notes.append(f"{dtype} subprocess failed (exit {p.returncode})")
            if dtype == "float64":
                raise SystemExit(f"float64 child failed (exit {p.returncode})")
            continue
        with open(out) as f:
            R[dtype] = json.load(f)
    git_end = machine_info()["git"]
    if git_end != machine["git"]:
        notes.append(library_note(machine["git"], git_end))
    R["cli"] = cli
    total = time.perf_counter() - t_start
    write_outputs(args.out, R, machine, "full" if args.full else "tiny" if args.tiny else "default", total, notes)
    shutil.rmtree(tmp, ignore_errors=True)


def write_outputs(out, R, machine, run, total, notes):
    R["recommendations"] = recommendations(R)
    stem = os.path.splitext(out)[0]
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    figs = plots(R, stem)
    report = make_report(R, machine, run, total, R["cli"], notes)
    report += "Figures: " + ", ".join(os.path.basename(f) for f in figs) + "\n"
    print(write_text(out, report))
    write_json(stem + ".json", dict(machine=machine, total_s=total, run=run, results=R, notes=notes))


if __name__ == "__main__":
    main()
