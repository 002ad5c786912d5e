"""Validates estimators of dV/dmu (V: steady mean x velocity of the flowing grains of a
chute flow) against paired ensemble central finite differences of steady V, before
anything is fitted with them (issue 16).

Scene: 10 x 5 d box, rough base, diameters uniform in [0.85, 1.15] (a monodisperse pile
of this box at 24 deg, h = 8 flowed steadily at V ~ 0.6 for one seed and kept
accelerating to V = 2.4 after 130 tau for the other), Hooke grains k_n = 2e4, gamma_n = 50,
k_t = 2/7 k_n, gamma_t = 0, dt = 6.25e-4 (t_c/25 for unit grains, t_c/20 for the smallest
pair), float32. Operating points (theta, h, mu) in POINTS: two angles x two heights at
mu = 0.5, and one point at mu = 0.3. Per point (settings in FULL; every stage cached in
experiments/results/cache/flow_rule_gradients/full/, so a rerun resumes):
1. piles: one settled pile per (h, seed);
2. steady starts: each pile tilted, mu set, run spin_tau from rest, then snap_tau more
   with a start every tau (V sampled every 0.25 tau);
3. estimators from the starts: `implicit_gradient` at W = 48 steps (0.03 tau, as the
   note's prototype; chosen before any measurement) and a W sweep, jackknife over the FD
   members' blocks (groups: seed x block_tau); `paired_implicit_gradient` at T = 4 tau
   from a start every 4 tau (added after the first point's implicit AD failed); the
   baseline `windowed_gradient` at W = 48 steps (all starts) and at 1 tau (FD members);
4. reference: `paired_difference` from the starts every block_tau of each seed (the FD
   members) at mu +- 0.2 mu, averaged over relax_tau..relax_tau + average_tau after the
   change; at `long_points` also over 50-100 tau (the same members, run twice as long; the
   25-50 tau reference is then read from that run's samples: the same trajectories as a
   separate 50 tau run, which uses the same compiled chunks).
Acceptance (per point): the estimate has the FD's sign, and |est - FD| <= 2 sqrt(se_est^2
+ se_FD^2) and <= 0.25 |FD|. Writes experiments/results/flow_rule_gradients.{md,json,png}.

    python experiments/flow_rule_gradients.py            # everything (resumes from the cache)
    python experiments/flow_rule_gradients.py --points 0 1   # only these points of POINTS
    python experiments/flow_rule_gradients.py --points 3 4 --tilt-only 0 1 2   # as in session 17
    python experiments/flow_rule_gradients.py --quick    # a tiny end-to-end check (cache/.../quick, /tmp output)
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")

MATERIAL = dict(k_n=2e4, gamma_n=50.0, mu=0.5, dt=6.25e-4)
POINTS = [(24.0, 8.0, 0.5), (25.0, 8.0, 0.5), (23.0, 8.0, 0.3), (24.0, 10.0, 0.5), (25.0, 10.0, 0.5)]
FULL = dict(lx=10.0, ly=5.0, polydispersity=0.15, seeds=(0, 1), spin_tau=100.0, snap_tau=32.0, block_tau=8.0,
            relax_tau=25.0,
            average_tau=25.0, rel_delta=0.2, window=48, windows=(16, 48, 160, 480), long_window_tau=1.0,
            paired_every=4, eps=0.1, paired_window_tau=4.0, paired_windows_tau=(1.0, 2.0, 3.0, 4.0), points=POINTS,
            long_points=POINTS, long_relax_tau=50.0, long_average_tau=50.0,
            held_every=4, held_window_tau=16.0, held_settle_tau=2.0, held_dz=1.0,
            held_windows_tau=((0.0, 1.0), (2.0, 4.0), (2.0, 8.0), (4.0, 8.0), (4.0, 16.0), (8.0, 16.0)),
            tilt_delta=0.5)
QUICK = dict(lx=4.0, ly=4.0, polydispersity=0.15, seeds=(0, 1), spin_tau=2.0, snap_tau=2.0, block_tau=1.0,
             relax_tau=0.5,
             average_tau=0.5, rel_delta=0.2, window=48, windows=(16, 48), long_window_tau=0.1,
             paired_every=2, eps=0.1, paired_window_tau=0.5, paired_windows_tau=(0.25, 0.5), points=[(26.0, 4.0, 0.5)],
             long_points=[(26.0, 4.0, 0.5)], long_relax_tau=1.0, long_average_tau=1.0,
             held_every=2, held_window_tau=0.5, held_settle_tau=0.1, held_dz=1.0,
             held_windows_tau=((0.1, 0.3), (0.1, 0.5)), tilt_delta=0.5)
SAMPLE_TAU = 0.25


def steps_of(tau, dt):
    n = tau / dt
    if abs(n - round(n)) > 1e-6:
        raise ValueError(f"{tau} tau is not a whole number of steps of {dt}")
    return int(round(n))


def tag(point):
    theta, h, mu = point
    return f"theta{theta:g}_h{h:g}_mu{mu:g}"


def pile(cfg, cache, h, seed):
    """The settled pile (h, seed) (cached as a run-file checkpoint)."""
    from jaxdem import io
    from jaxdem.app import chute_run as CR
    from jaxdem.scenes import chute as CH
    config = CH.ChuteConfig(theta=0.0, height=h, lx=cfg["lx"], ly=cfg["ly"], seed=seed,
                            polydispersity=cfg["polydispersity"])
    path = os.path.join(cache, f"pile_h{h:g}_s{seed}.h5")
    if os.path.exists(path):
        scene, params, state = io.load_checkpoint(path)
        return CH.Chute(config, scene, params, state, 0.0), 0.0
    t0 = time.perf_counter()
    chute = CH.build(config, settle_steps=200_000, **MATERIAL)
    with io.RunFile(path + ".tmp", chute.scene, chute.params,
                    meta=CR.run_meta(chute, 1, sample_every=1)) as f:
        f.write_checkpoint(chute.state)
    os.replace(path + ".tmp", path)
    return chute, time.perf_counter() - t0


def steady_starts(cfg, cache, point):
    """Steady states of a point: (scene, params (members,), state (members,), info),
    members = seeds x snapshots (one per tau over snap_tau, after spin_tau of flow)."""
    import jax
    import jax.numpy as jnp
    import jaxdem as jd
    from jaxdem import io
    from jaxdem.scenes import chute as CH
    from calibrate import flow_gradients as FG
    theta, h, mu = point
    path = os.path.join(cache, f"starts_{tag(point)}.h5")
    info_path = os.path.join(cache, f"starts_{tag(point)}.json")
    if os.path.exists(path) and os.path.exists(info_path):
        scene, params, state = io.load_checkpoint(path)
        with open(info_path) as f:
            info = json.load(f)
        m = state.position.shape[0]
        return scene, jax.tree.map(lambda a: jnp.stack([a] * m), params), state, info
    chutes, build_s = zip(*[pile(cfg, cache, h, s) for s in cfg["seeds"]])
    chutes = [CH.tilt(c, theta) for c in chutes]
    chutes = [dataclasses.replace(c, params=FG.with_parameters(c.params, {"mu": mu})) for c in chutes]
    scene, params, state, _ = CH.ensemble(chutes)
    dt = MATERIAL["dt"]
    every = steps_of(SAMPLE_TAU, dt)
    t0 = time.perf_counter()
    state, v_spin, _ = jd.run(scene, params, state, steps_of(cfg["spin_tau"], dt), observe=FG.mean_vx,
                              observe_every=every, chunk=steps_of(1.0, dt) * 8 if cfg["spin_tau"] >= 8 else every,
                              ensemble=True)
    snaps, v_snap = [], []
    per_tau = steps_of(1.0, dt) if cfg["snap_tau"] >= 8 else steps_of(cfg["block_tau"] / 4, dt)
    n_snap = int(round(cfg["snap_tau"] / (per_tau * dt)))
    for _ in range(n_snap):
        snaps.append(state)
        state, v, _ = jd.run(scene, params, state, per_tau, observe=FG.mean_vx, observe_every=every, chunk=per_tau,
                             ensemble=True)
        v_snap.append(np.asarray(v))
    wall = time.perf_counter() - t0
    n_seeds = len(cfg["seeds"])
    print(f"{tag(point)}: steady starts in {wall:.0f} s, V at the end {np.asarray(v_snap[-1])[-1]}", flush=True)
    members = [jax.tree.map(lambda a, s=s: a[s], snap).replace(step=jnp.zeros((), jnp.int32))
               for s in range(n_seeds) for snap in snaps]  # seed-major
    starts = jd.stack_states(scene, members)
    series = np.concatenate([np.asarray(v_spin), np.concatenate(v_snap)]).T  # (seeds, samples)
    t = every * dt * np.arange(1, series.shape[1] + 1)
    snap_t = cfg["spin_tau"] + per_tau * dt * np.arange(n_snap)
    block = int(round(cfg["block_tau"] / (per_tau * dt)))
    from jaxdem import analysis as M
    tail = t > cfg["spin_tau"]
    drift = [M.relative_drift(t[tail], series[s, tail], cfg["snap_tau"])[:2] for s in range(n_seeds)]
    info = dict(point=list(point), n_mobile=int(np.sum(~np.asarray(members[0].frozen))), snap_t=snap_t.tolist(),
                groups=[s * 1000 + k // block for s in range(n_seeds) for k in range(n_snap)],
                fd_members=[s * n_snap + k for s in range(n_seeds) for k in range(0, n_snap, block)],
                series_t=t.tolist(), series=series.tolist(), snap_drift=drift,
                V_snap_window=[float(series[s, tail].mean()) for s in range(n_seeds)],
                prep_wall_s=wall, build_wall_s=list(build_s), prep_tau=n_seeds * (t[-1]),
                prep_particle_steps=n_seeds * len(t) * every * int(np.sum(~np.asarray(members[0].frozen))))
    with io.RunFile(path + ".tmp", scene, jax.tree.map(lambda a: a[0], params),
                    meta=dict(note=f"steady starts of {tag(point)}")) as f:
        f.write_checkpoint(starts)
    os.replace(path + ".tmp", path)
    with open(info_path, "w") as f:
        json.dump(info, f)
    m = len(members)
    return scene, jax.tree.map(lambda a: jnp.stack([a[0]] * m), params), starts, info


def gradient_record(g):
    """A FlowGradient as JSON-ready dict."""
    d = dataclasses.asdict(g)
    d["names"] = list(g.names)
    d["members"] = {k: np.asarray(v).tolist() for k, v in g.members.items()}
    return d


def cached(path, compute):
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    rec = gradient_record(compute())
    with open(path + ".tmp", "w") as f:
        json.dump(rec, f)
    os.replace(path + ".tmp", path)
    return rec


def subset(tree, idx):
    import jax
    return jax.tree.map(lambda a: a[np.asarray(idx)], tree)


def paired_implicit(cfg, cache, point, starts):
    """The paired implicit estimate of a point from a start every `paired_every` tau
    (cached; `starts()` gives the point's (scene, params, state, info))."""
    from calibrate import flow_gradients as FG

    def compute():
        scene, params, state, info = starts()
        groups = np.asarray(info["groups"])
        idx = np.arange(0, len(groups), cfg["paired_every"])
        return FG.paired_implicit_gradient(
            scene, subset(params, idx), subset(state, idx), "mu", delta=cfg["rel_delta"] * point[2], eps=cfg["eps"],
            window_steps=steps_of(cfg["paired_window_tau"], MATERIAL["dt"]),
            sample_every=steps_of(SAMPLE_TAU, MATERIAL["dt"]),
            windows=[steps_of(x, MATERIAL["dt"]) for x in cfg["paired_windows_tau"]], groups=groups[idx])

    return cached(os.path.join(cache, f"paired_implicit_{tag(point)}.json"), compute)


def held_implicit(cfg, cache, point, starts, profile=False):
    """The held implicit estimate of a point from a start every `held_every` tau (cached):
    V held (profile False) or the velocity profile held in slabs of held_dz."""
    from calibrate import flow_gradients as FG

    def compute():
        scene, params, state, info = starts()
        groups = np.asarray(info["groups"])
        idx = np.arange(0, len(groups), cfg["held_every"])
        dt = MATERIAL["dt"]
        return FG.held_implicit_gradient(
            scene, subset(params, idx), subset(state, idx), ("mu",), rel_delta=cfg["rel_delta"], eps=cfg["eps"],
            window_steps=steps_of(cfg["held_window_tau"], dt), settle_steps=steps_of(cfg["held_settle_tau"], dt),
            windows=[(steps_of(a, dt), steps_of(b, dt)) for a, b in cfg["held_windows_tau"]], groups=groups[idx],
            dz=cfg["held_dz"] if profile else None)

    name = "held_profile" if profile else "held_implicit"
    return cached(os.path.join(cache, f"{name}_{tag(point)}.json"), compute)


def reference(cfg, cache, point, starts, relax_tau, average_tau, name, parameter="mu"):
    """The paired FD in `parameter` (mu: +- rel_delta mu; theta: +- tilt_delta
    degrees) of a point from its FD members (cached as `name`)."""
    from calibrate import flow_gradients as FG
    delta = cfg["rel_delta"] * point[2] if parameter == "mu" else cfg["tilt_delta"]

    def compute():
        scene, params, state, info = starts()
        idx = info["fd_members"]
        return FG.paired_difference(
            scene, subset(params, idx), subset(state, idx), parameter, delta=delta,
            relax_steps=steps_of(relax_tau, MATERIAL["dt"]), average_steps=steps_of(average_tau, MATERIAL["dt"]),
            sample_every=steps_of(SAMPLE_TAU, MATERIAL["dt"]))

    return cached(os.path.join(cache, f"{name}_{tag(point)}.json"), compute)


def estimate_point(cfg, cache, point):
    """Every estimate of a point (cached stages are read, not recomputed; the steady
    starts are loaded only when a stage needs them)."""
    from calibrate import flow_gradients as FG
    loaded = {}

    def starts():
        if not loaded:
            loaded["starts"] = steady_starts(cfg, cache, point)
        return loaded["starts"]

    info_path = os.path.join(cache, f"starts_{tag(point)}.json")
    if os.path.exists(info_path) and os.path.exists(info_path[:-5] + ".h5"):
        with open(info_path) as f:
            info = json.load(f)
    else:
        info = starts()[3]
    dt = MATERIAL["dt"]
    fd_idx = info["fd_members"]
    groups = np.asarray(info["groups"])
    out = dict(point=point, info=info)
    out["implicit"] = {}
    for w in cfg["windows"]:
        out["implicit"][w] = cached(os.path.join(cache, f"implicit_W{w}_{tag(point)}.json"),
                                    lambda w=w: FG.implicit_gradient(*starts()[:3], ("mu",), w, groups=groups))
    out["windowed"] = cached(os.path.join(cache, f"windowed_W{cfg['window']}_{tag(point)}.json"),
                             lambda: FG.windowed_gradient(*starts()[:3], ("mu",), cfg["window"], groups=groups))
    long_w = steps_of(cfg["long_window_tau"], dt)
    out["windowed_long"] = cached(os.path.join(cache, f"windowed_W{long_w}_{tag(point)}.json"),
                                  lambda: FG.windowed_gradient(starts()[0], subset(starts()[1], fd_idx),
                                                               subset(starts()[2], fd_idx), ("mu",), long_w))
    est = out["implicit"][cfg["window"]]
    print(f"{tag(point)}: implicit {est['value']['mu']:.3f} +- {est['sem']['mu']:.3f}, direct AD "
          f"{out['windowed']['value']['mu']:.3g}; {long_w} steps {out['windowed_long']['value']['mu']:.3g}", flush=True)
    out["paired_implicit"] = pi = paired_implicit(cfg, cache, point, starts)
    print(f"{tag(point)}: paired implicit {pi['value']['mu']:.3f} +- {pi['sem']['mu']:.3f}", flush=True)
    out["held_implicit"] = hi = held_implicit(cfg, cache, point, starts)
    print(f"{tag(point)}: held implicit {hi['value']['mu']:.3f} +- {hi['sem']['mu']:.3f}", flush=True)
    out["held_profile"] = hp = held_implicit(cfg, cache, point, starts, profile=True)
    print(f"{tag(point)}: held profile {hp['value']['mu']:.3f} +- {hp['sem']['mu']:.3f}", flush=True)
    if tuple(point) in [tuple(q) for q in cfg["long_points"]]:
        out["fd_long"] = reference(cfg, cache, point, starts, cfg["long_relax_tau"], cfg["long_average_tau"], "fd_long")
        out["fd"] = early_reference(out["fd_long"], cfg["relax_tau"], cfg["average_tau"])
        out["fd_theta_long"] = reference(cfg, cache, point, starts, cfg["long_relax_tau"], cfg["long_average_tau"],
                                         "fd_theta_long", "theta")
    else:
        out["fd"] = reference(cfg, cache, point, starts, cfg["relax_tau"], cfg["average_tau"], "fd")
    print(f"{tag(point)}: FD {out['fd']['value']['mu']:.3f} +- {out['fd']['sem']['mu']:.3f}", flush=True)
    return out


def early_reference(rec, relax_tau, average_tau):
    """The paired FD record of a shorter run (V over relax_tau..relax_tau + average_tau)
    read from the samples of a longer one's record `rec` (same members, same start)."""
    from calibrate import flow_gradients as FG
    m, delta = rec["members"], rec["settings"]["delta"]
    t = np.asarray(m["t"])
    window = (t > relax_tau + 1e-9) & (t <= relax_tau + average_tau + 1e-9)
    kept = t <= relax_tau + average_tau + 1e-9
    plus, minus = (np.asarray(m[k])[:, window].mean(axis=1) for k in ("series_plus", "series_minus"))
    value, sem = FG.jackknife(lambda d: d / (2 * delta), [plus - minus])
    share = (relax_tau + average_tau) / (rec["settings"]["relax_tau"] + rec["settings"]["average_tau"])
    members = dict(V_plus=plus.tolist(), V_minus=minus.tolist(), t=t[kept].tolist(),
                   series_plus=np.asarray(m["series_plus"])[:, kept].tolist(),
                   series_minus=np.asarray(m["series_minus"])[:, kept].tolist())
    return dict(rec, value={"mu": float(value)}, sem={"mu": float(sem)}, members=members,
                steps=int(round(rec["steps"] * share)), simulated_tau=rec["simulated_tau"] * share,
                particle_steps=int(round(rec["particle_steps"] * share)), wall_s=rec["wall_s"] * share,
                settings=dict(rec["settings"], relax_tau=relax_tau, average_tau=average_tau,
                              read_from_longer_run=True))


TILT_WINDOWS = ((0.02, 0.1), (0.02, 0.2), (0.1, 0.2), (0.2, 0.4), (0.25, 0.5), (0.5, 1.0))  # of the run
TILT_R_WINDOW = (0.1, 0.2)  # of the run: R of the tilt-referenced estimate (10-20 tau of 100)


def _responses(rec):
    """Times (tau after the change) and per-member (V+ - V-)/(2 delta) of a paired FD record."""
    m = rec["members"]
    return np.asarray(m["t"]), (np.asarray(m["series_plus"]) - np.asarray(m["series_minus"])) / (
        2 * rec["settings"]["delta"])


def tilt_check(point, th, mu, held_records=()):
    """The paired FD in theta (record `th`) against the one in mu (`mu`: the long
    reference, or a shorter run from the same members) at `point`: steady dV/dtheta (per
    degree), the ratio R = (dV/dmu)/(dV/dtheta) of the two responses per window of tau
    after the change (jackknife over members; windows past the mu run's end left out),
    the held runs' ratio (dA/dmu)/(dA/dtheta) with dA/dtheta = g cos theta per degree
    (gravity's), and the tilt-referenced estimate dV/dmu = R(TILT_R_WINDOW) dV/dtheta: if
    mu acts on the flow as a change of tilt does (one slow variable), R is the same at
    every time, so a short window gives it, and dV/dtheta is what a calibration's sweep
    over angles supplies."""
    from calibrate import flow_gradients as FG
    t, a = _responses(th)
    t_mu, b = _responses(mu)
    run = th["settings"]["relax_tau"] + th["settings"]["average_tau"]

    def ratio(lo, hi):
        if hi > t_mu[-1] + 1e-9:
            return None
        inside = lambda times: (times > lo + 1e-9) & (times <= hi + 1e-9)
        return FG.jackknife(lambda x, y: x / y, [b[:, inside(t_mu)].mean(axis=1), a[:, inside(t)].mean(axis=1)])

    windows = []
    for lo, hi in (np.asarray(TILT_WINDOWS) * run).tolist():
        r = ratio(lo, hi)
        windows.append(dict(lo=lo, hi=hi, R=None if r is None else float(r[0]), se=None if r is None else float(r[1])))
    g_cos = np.cos(np.deg2rad(point[0])) * np.pi / 180
    held = {rec["settings"].get("hold", "mean"): FG.jackknife(lambda x: x / g_cos, [
        np.asarray(rec["members"]["dA_dp"])[:, 0]]) for rec in held_records}
    slope, slope_se = th["value"]["theta"], th["sem"]["theta"]
    lo, hi = (np.asarray(TILT_R_WINDOW) * run).tolist()
    r, r_se = ratio(lo, hi)
    est = float(r * slope)
    est_se = float(abs(est) * np.hypot(r_se / r, slope_se / slope))
    share = hi / (mu["settings"]["relax_tau"] + mu["settings"]["average_tau"])
    cost = dict(tau=2 * share * mu["simulated_tau"], particle_steps=2 * share * mu["particle_steps"],
                wall_s=share * mu["wall_s"] + hi / run * th["wall_s"])
    estimate = dict(estimator=f"tilt-referenced: R over {lo:g}-{hi:g} tau x dV/dtheta", method="tilt",
                    value=est, se=est_se, cost=cost, settings=dict(R=float(r), R_se=float(r_se), window=[lo, hi]))
    return dict(dV_dtheta=slope, dV_dtheta_se=slope_se, settings=th["settings"],
                cost=dict(tau=th["simulated_tau"], particle_steps=th["particle_steps"], wall_s=th["wall_s"]),
                R_by_window=windows, held_R={k: [float(v), float(e)] for k, (v, e) in held.items()},
                estimate=estimate)


def tilt_of_earlier_point(cfg, cache, p):
    """The tilt check of a point carried from an earlier results file, from the cache's
    theta FD and first-20-tau mu FD of its FD members (`--tilt-only`), if the cache has
    them and its steady starts are those of the earlier run (same V over the start window:
    the starts are recomputed bit for bit from the seeds); else None."""
    point = (p["theta"], p["h"], p["mu"])
    paths = [os.path.join(cache, f"{n}_{tag(point)}.json") for n in ("fd_theta_long", "fd_first20", "starts")]
    if not all(os.path.exists(x) for x in paths):
        return None
    th, mu, info = (json.load(open(x)) for x in paths)
    if not np.allclose(info["V_snap_window"], p["steady"]["V_start_window"], rtol=1e-6, atol=0):
        return None
    return tilt_check(point, th, mu)


def tilt_only(cfg, cache, point):
    """For a point carried from an earlier results file: its steady starts, the paired
    theta FD (long) and the first 20 tau of the paired mu FD (the same trajectories as the
    long reference's first 20 tau: same members, same chunks), all cached."""
    loaded = {}

    def starts():
        if not loaded:
            loaded["starts"] = steady_starts(cfg, cache, point)
        return loaded["starts"]

    th = reference(cfg, cache, point, starts, cfg["long_relax_tau"], cfg["long_average_tau"], "fd_theta_long",
                   "theta")
    run = cfg["long_relax_tau"] + cfg["long_average_tau"]
    mu = reference(cfg, cache, point, starts, 0.0, TILT_R_WINDOW[1] * run, "fd_first20", "mu")
    print(f"{tag(point)}: dV/dtheta {th['value']['theta']:.3f} +- {th['sem']['theta']:.3f} per degree; mu FD over "
          f"0-{TILT_R_WINDOW[1] * run:g} tau {mu['value']['mu']:.3f} +- {mu['sem']['mu']:.3f}", flush=True)


def add_tilt_rows(cfg, cache, summary):
    """Puts every point's tilt check (computed, or for a carried point from the cache)
    and its tilt-referenced estimate in the estimator rows and verdicts."""
    for p in summary["points"]:
        if p.get("tilt") is None:
            p["tilt"] = tilt_of_earlier_point(cfg, cache, p)
        if p["tilt"] is None or any(e["method"] == "tilt" for e in p["estimators"]):
            continue
        e = dict(p["tilt"]["estimate"])
        e["verdict"] = verdict(e["value"], e["se"], p["fd"], p["fd_se"])
        p["estimators"].append(e)
        if p["fd_long"] is not None:
            p["fd_long"]["verdicts"][e["estimator"]] = verdict(e["value"], e["se"], p["fd_long"]["fd"],
                                                               p["fd_long"]["fd_se"])
    return dict(summary, passed_everywhere=passed_everywhere(summary["points"]))


def verdict(est, se_est, fd, se_fd):
    """Acceptance: same sign, within combined 2 sigma, within 25% of the FD."""
    diff = abs(est - fd)
    sign = bool(np.sign(est) == np.sign(fd))
    sigma2 = bool(diff <= 2 * np.hypot(se_est, se_fd))
    rel = bool(diff <= 0.25 * abs(fd))
    return dict(sign=sign, within_2sigma=sigma2, within_25pct=rel, passed=sign and sigma2 and rel,
                z=float(diff / np.hypot(se_est, se_fd)), rel_diff=float((est - fd) / abs(fd)))


def fd_windows(fd, edges):
    """The FD's member-mean (V+ - V-)/(2 delta) over windows (lo, hi] of tau after the
    change, with its standard error: the relaxation of the reference."""
    t, d = _responses(fd)
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        per = d[:, (t > lo + 1e-9) & (t <= hi + 1e-9)].mean(axis=1)
        out.append((float(lo), float(hi), float(per.mean()), float(per.std(ddof=1) / np.sqrt(len(per)))))
    return out


def estimators(cfg, r):
    """(label, record) of every estimate at a point, in table order."""
    dt = MATERIAL["dt"]
    rows = [(f"implicit AD, W = {w} steps ({w * dt:.3g} tau)" + (" [pre-registered]" if w == cfg["window"] else ""),
             r["implicit"][w]) for w in cfg["windows"]]
    rows.append((f"paired implicit, T = {cfg['paired_window_tau']:g} tau", r["paired_implicit"]))
    if "held_implicit" in r:
        rows.append((f"held implicit, V held, A over {cfg['held_settle_tau']:g}-{cfg['held_window_tau']:g} tau",
                     r["held_implicit"]))
    if "held_profile" in r:
        rows.append((f"held implicit, profile held, A over {cfg['held_settle_tau']:g}-{cfg['held_window_tau']:g} tau",
                     r["held_profile"]))
    rows.append((f"direct AD of V (baseline), W = {cfg['window']} steps", r["windowed"]))
    rows.append((f"direct AD of V (baseline), W = {cfg['long_window_tau']:g} tau", r["windowed_long"]))
    return rows


def summarize(cfg, results, wall_total):
    points = []
    for r in results:
        theta, h, mu = r["point"]
        fd = r["fd"]
        f, se_f = fd["value"]["mu"], fd["sem"]["mu"]
        est_rows = []
        for label, g in estimators(cfg, r):
            est_rows.append(dict(estimator=label, method=g["method"], value=g["value"]["mu"], se=g["sem"]["mu"],
                                 verdict=verdict(g["value"]["mu"], g["sem"]["mu"], f, se_f),
                                 cost=dict(tau=g["simulated_tau"], particle_steps=g["particle_steps"],
                                           wall_s=g["wall_s"]), settings=g["settings"]))
        lam = [-float(np.mean(r["implicit"][w]["members"]["dA_dV"])) for w in cfg["windows"]]
        end = cfg["relax_tau"] + cfg["average_tau"]
        edges = [0, 5, 10, 15, 20, 25] + [end - cfg["average_tau"] / 2, end]
        long = None
        if "fd_long" in r:
            fl = r["fd_long"]
            lf, lse = fl["value"]["mu"], fl["sem"]["mu"]
            end = fl["settings"]["relax_tau"] + fl["settings"]["average_tau"]
            long = dict(fd=lf, fd_se=lse, settings=fl["settings"],
                        cost=dict(tau=fl["simulated_tau"], particle_steps=fl["particle_steps"], wall_s=fl["wall_s"]),
                        relaxation=fd_windows(fl, list(np.linspace(0, end, 11))),
                        verdicts={e["estimator"]: verdict(e["value"], e["se"], lf, lse)
                                  for e in est_rows if e["method"] != "windowed"})
        points.append(dict(theta=theta, h=h, mu=mu, n_mobile=r["info"]["n_mobile"], fd_long=long,
                           tilt=(tilt_check(r["point"], r["fd_theta_long"], r["fd_long"],
                                            [r[k] for k in ("held_implicit", "held_profile") if k in r])
                                 if "fd_theta_long" in r else None),
                           V=float(np.mean(r["implicit"][cfg["window"]]["members"]["V0"])),
                           V_plus=float(np.mean(fd["members"]["V_plus"])),
                           V_minus=float(np.mean(fd["members"]["V_minus"])),
                           fd=f, fd_se=se_f, fd_settings=fd["settings"],
                           fd_cost=dict(tau=fd["simulated_tau"], particle_steps=fd["particle_steps"],
                                        wall_s=fd["wall_s"]),
                           fd_relaxation=fd_windows(fd, sorted(set(edges))),
                           dA_dV_by_window={int(w): -x for w, x in zip(cfg["windows"], lam)},
                           dA_dmu_by_window={
                               int(w): float(np.mean(np.asarray(r["implicit"][w]["members"]["dA_dp"])[:, 0]))
                                             for w in cfg["windows"]},
                           paired_by_window={int(w): v for w, v in
                                             r["paired_implicit"]["settings"]["by_window"].items()},
                           held_by_window={r[k]["settings"].get("hold", "mean"): r[k]["settings"]["by_window"]
                                           for k in ("held_implicit", "held_profile") if k in r},
                           held_members=(r["held_implicit"]["settings"]["members"] if "held_implicit" in r else None),
                           estimators=est_rows,
                           prep=dict(tau=r["info"]["prep_tau"], particle_steps=r["info"]["prep_particle_steps"],
                                     wall_s=r["info"]["prep_wall_s"]),
                           steady=dict(V_start_window=r["info"]["V_snap_window"], drift=r["info"]["snap_drift"])))
    return dict(config={k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()}, material=MATERIAL,
                sample_tau=SAMPLE_TAU, points=points, passed_everywhere=passed_everywhere(points),
                wall_total_s=wall_total, points_from_earlier_runs=[], cpu_devices=_devices())


def _devices():
    import jax
    return jax.device_count()


def passed_everywhere(points):
    """Estimator label -> passed at every point (the windowed baseline is not an estimate)."""
    passed = {}
    for p in points:
        for e in p["estimators"]:
            if e["method"] != "windowed":
                passed.setdefault(e["estimator"], []).append(e["verdict"]["passed"])
    return {k: all(v) and len(v) == len(points) for k, v in passed.items()}


def merge_earlier(summary, path):
    """Adds to `summary` the points of the plan it lacks from the results file at `path`
    (an earlier invocation's, whose cache may be gone), if that file has the same settings
    apart from which points get the long reference; points in plan order."""
    if not os.path.exists(path):
        return summary
    with open(path) as f:
        earlier = json.load(f)
    # the held and tilt stages came later: earlier points are kept without their rows
    same = lambda c: {k: v for k, v in json.loads(json.dumps(c)).items()
                      if k != "long_points" and not k.startswith(("held_", "tilt_"))}
    if same(earlier["config"]) != same(summary["config"]) or earlier["material"] != summary["material"]:
        return summary
    key = lambda p: (p["theta"], p["h"], p["mu"])
    have = {key(p): p for p in summary["points"]}
    borrowed = [p for p in earlier["points"] if key(p) not in have]
    have.update({key(p): p for p in borrowed})
    order = [tuple(q) for q in summary["config"]["points"]]
    points = sorted(have.values(), key=lambda p: order.index(key(p)) if key(p) in order else len(order))
    return dict(summary, points=points, passed_everywhere=passed_everywhere(points),
                points_from_earlier_runs=[tag(key(p)) for p in borrowed])


def write_markdown(summary, path):
    cfg = summary["config"]
    dt = MATERIAL["dt"]
    long_run = cfg["long_relax_tau"] + cfg["long_average_tau"]
    yes = lambda b: "yes" if b else "**no**"
    lines = [
        "# dV/dmu of steady chute flow: estimators against paired finite differences",
        "",
        "Written by `python experiments/flow_rule_gradients.py` (issue 16; resumes from its cache). Scene: "
        f"{cfg['lx']:g} x {cfg['ly']:g} d box, rough base, Hooke grains with diameters uniform in "
        f"[{1 - cfg['polydispersity']:g}, {1 + cfg['polydispersity']:g}], k_n = {MATERIAL['k_n']:g}, "
        f"gamma_n = {MATERIAL['gamma_n']:g}, k_t = 2/7 k_n, gamma_t = 0, dt = {dt:g} tau (t_c/20 for the smallest "
        "pair), float32, one core shared with other work (wall times are upper bounds).",
        f"Steady states: per point {len(cfg['seeds'])} piles (seeds {cfg['seeds']}) tilted from rest and run "
        f"{cfg['spin_tau']:g} tau, then {cfg['snap_tau']:g} tau with a start every tau.",
        f"**FD (reference)**: paired central differences at mu +- {cfg['rel_delta']:g} mu from the starts every "
        f"{cfg['block_tau']:g} tau of each seed ({len(cfg['seeds'])} x {int(cfg['snap_tau'] // cfg['block_tau'])} "
        f"members), V averaged over {cfg['relax_tau']:g}-{cfg['relax_tau'] + cfg['average_tau']:g} tau "
        "after the change; error: standard error over members.",
        "**Implicit AD**: -(dA/dmu)/(dA/dV) over W steps from every start (forward mode; dA/dV by scaling the flowing "
        "grains' velocities and spins by 1 + eps); error: jackknife over the FD members' blocks "
        f"(seed x {cfg['block_tau']:g} tau). W = {cfg['window']} steps ({cfg['window'] * dt:g} tau, as the note's "
        "prototype) was chosen before any measurement; the other W are a sweep.",
        f"**Paired implicit**: the same ratio with both partials from paired central differences (mu +- "
        f"{cfg['rel_delta']:g} mu; velocities x (1 +- {cfg['eps']:g})) of V averaged over T = "
        f"{cfg['paired_window_tau']:g} tau, from a start every {cfg['paired_every']} tau; added after the first "
        "point's implicit AD failed (T chosen then, before its result); jackknife as above.",
        f"**Held implicit**: the same ratio with the slow variable held: every run keeps the flowing grains' mean "
        "x velocity at its start value (a uniform shift every 16 steps), so V cannot relax and the rest of the "
        f"flow settles at fixed V; A is the held flow's mean acceleration (minus the shift rate) over "
        f"{cfg['held_settle_tau']:g}-{cfg['held_window_tau']:g} tau, dA/dmu from mu +- {cfg['rel_delta']:g} mu, "
        f"dA/dV from V held at V0 (1 +- {cfg['eps']:g}); from a start every {cfg['held_every']} tau; added in "
        "session 17 after every free-window estimator failed, settings fixed before its first result; run at the "
        "points whose cache held their steady starts (the others are carried from earlier runs without it); "
        f"on {summary.get('cpu_devices', 1)} XLA CPU device(s). **Profile held**: the same with the whole "
        f"velocity profile held (each {cfg['held_dz']:g} d slab's mean x velocity shifted back to its start value; "
        "dA/dV from the profile held at 1 +- eps times its start), added after the V-held runs showed their dA/dV "
        "fading over 16 tau (the shape of the profile is a slow variable of its own).",
        f"**Tilt-referenced**: dV/dmu = R dV/dtheta, R = (dV/dmu)/(dV/dtheta) the ratio of the paired responses to "
        f"mu +- {cfg['rel_delta']:g} mu and theta +- {cfg['tilt_delta']:g} deg from the FD members over "
        f"{TILT_R_WINDOW[0] * long_run:g}-{TILT_R_WINDOW[1] * long_run:g} tau after the change, dV/dtheta here from "
        f"the paired theta FD over {cfg['long_relax_tau']:g}-{long_run:g} tau (in a calibration: from the sweep "
        "over the targets' angles; its cost is not in the "
        "row's); R's window was chosen from the h = 10 points' data (session 17), the h = 8 points were run after "
        "that choice and are its test.",
        "**Direct AD** (baseline): d/dmu of the window mean of V (not an estimate of dV/dmu).",
        "Acceptance per point: the FD's sign, |est - FD| <= 2 sqrt(se^2 + se_FD^2) and <= 25% of |FD|; "
        "z = |est - FD| / sqrt(se^2 + se_FD^2), rel. diff = (est - FD)/|FD|.",
        "",
        "Points of the plan not in this table (not run): " + (", ".join(
            f"theta = {t:g}, h = {h:g}, mu = {m:g}" for t, h, m in cfg["points"]
            if (t, h, m) not in [(p["theta"], p["h"], p["mu"]) for p in summary["points"]]) or "none") + ".",
        "Points carried from the results file of an earlier invocation (numbers as computed then; their cache "
        "is gone, so a rerun recomputes them): " + (", ".join(summary.get("points_from_earlier_runs", [])) or "none")
        + ". Where the long reference was run, the 25-50 tau reference of the points computed in this invocation "
        "is read from its first 50 tau; the earlier points ran it separately, from the same starts.",
        "",
        "| theta | h | mu | grains | V | estimator | dV/dmu | FD dV/dmu | z | rel. diff | sign | 2 sigma | 25% | "
        "passed | tau | particle-steps | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in summary["points"]:
        lines.append(f"| {p['theta']:g} | {p['h']:g} | {p['mu']:g} | {p['n_mobile']} | {p['V']:.3f} | **paired FD "
                     f"(reference)** | {p['fd']:.3f} +- {p['fd_se']:.3f} | | | | | | | | {p['fd_cost']['tau']:.4g} | "
                     f"{p['fd_cost']['particle_steps']:.3g} | {p['fd_cost']['wall_s']:.0f} |")
        for e in p["estimators"]:
            v, c = e["verdict"], e["cost"]
            checks = (f"{v['z']:.2f} | {100 * v['rel_diff']:+.0f}% | {yes(v['sign'])} | {yes(v['within_2sigma'])} | "
                      f"{yes(v['within_25pct'])} | {yes(v['passed'])}") if e["method"] != "windowed" else \
                "| | | | | (not an estimate)"
            lines.append(f"| | | | | | {e['estimator']} | {e['value']:.4g} +- {e['se']:.2g} | | {checks} | "
                         f"{c['tau']:.3g} | {c['particle_steps']:.3g} | {c['wall_s']:.1f} |")
    long_passed = {}
    for p in summary["points"]:
        for k, v in (p["fd_long"] or {}).get("verdicts", {}).items():
            long_passed.setdefault(k, []).append(v["passed"])
    n_long = sum(p["fd_long"] is not None for p in summary["points"])
    lines += ["", "Passed at every point in this table (against the 25-50 tau FD): " + "; ".join(
                  f"{k}: **{'yes' if v else 'no'}**" for k, v in summary["passed_everywhere"].items()) + ".",
              f"Against the long (50-100 tau) reference, at the {n_long} points that have it: " + "; ".join(
                  f"{k}: **{'yes' if all(v) and len(v) == n_long else 'no'}** ({sum(v)} of {len(v)})"
                  for k, v in long_passed.items()) + ".", "",
              "Cost columns: simulated tau summed over members (an AD window counts its W steps once: the tangents "
              "ride along), mobile particle-steps, wall seconds including compilation. The steady states every "
              "estimate starts from are shared and listed below.", "",
              "## Checks", "",
              "FD relaxation: member mean of (V+ - V-)/(2 delta) over windows of tau after the change of mu "
              "(a converged reference is flat over the last windows).", "",
              "| theta | h | mu | V(mu - delta), V(mu + delta) | " + " | ".join(
                  f"{lo:g}-{hi:g}" for lo, hi, _, _ in summary["points"][0]["fd_relaxation"]) + " |",
              "|---|---|---|---|" + "---|" * len(summary["points"][0]["fd_relaxation"])]
    for p in summary["points"]:
        lines.append(f"| {p['theta']:g} | {p['h']:g} | {p['mu']:g} | {p['V_minus']:.3f}, {p['V_plus']:.3f} | " +
                     " | ".join(f"{m:.2f} +- {se:.2f}" for _, _, m, se in p["fd_relaxation"]) + " |")
    lines += ["", "Implicit AD's parts against W (ensemble means): dA/dmu and dA/dV (1/tau; -1/dA/dV is a "
              "relaxation time), and the paired implicit ratio against T:", "",
              "| theta | h | mu | dA/dmu by W | dA/dV by W | paired implicit by T (tau) | steady starts: V per seed "
              "over the start window (drift over it, 95%) | steady states: tau, particle-steps, wall s |",
              "|---|---|---|---|---|---|---|---|"]
    for p in summary["points"]:
        a = ", ".join(f"{w}: {x:.3f}" for w, x in p["dA_dmu_by_window"].items())
        b = ", ".join(f"{w}: {x:.3f}" for w, x in p["dA_dV_by_window"].items())
        c = ", ".join(f"{int(w) * dt:g}: {x[0]:.2f} +- {x[1]:.2f}" for w, x in p["paired_by_window"].items())
        st = ", ".join(f"{vv:.3f} ({100 * d[0]:+.0f} +- {100 * d[1]:.0f}%)"
                       for vv, d in zip(p["steady"]["V_start_window"], p["steady"]["drift"]))
        q = p["prep"]
        lines.append(f"| {p['theta']:g} | {p['h']:g} | {p['mu']:g} | {a} | {b} | {c} | {st} | "
                     f"{q['tau']:.4g}, {q['particle_steps']:.3g}, {q['wall_s']:.0f} |")
    held = [p for p in summary["points"] if p.get("held_by_window")]
    if held:
        lines += ["", "Held implicit's parts against the averaging window (tau after the start; ensemble means, one "
                  "standard error over members). 'dA/dV the FD implies' is -(dA/dmu)/FD with the long reference "
                  "where there is one: the restoring rate of V that the held dA/dmu would need to agree.", "",
                  "| theta | h | mu | held | members | window (tau) | dA/dmu | dA/dV | dA/dV the FD implies | dV/dmu |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for p in held:
            fd = p["fd_long"]["fd"] if p["fd_long"] else p["fd"]
            for hold, w in [(k, w) for k, ws in p["held_by_window"].items() for w in ws]:
                lines.append(f"| {p['theta']:g} | {p['h']:g} | {p['mu']:g} | {hold} | {p['held_members']} | "
                             f"{w['settle'] * dt:g}-{w['end'] * dt:g} | "
                             f"{w['dA_dp'][0]:.4f} +- {w['dA_dp_sem'][0]:.4f} | "
                             f"{w['dA_dV']:.4f} +- {w['dA_dV_sem']:.4f} | {-w['dA_dp'][0] / fd:.4f} | "
                             f"{w['value'][0]:.3g} +- {w['sem'][0]:.2g} |")
    tilted = [p for p in summary["points"] if p.get("tilt")]
    if tilted:
        lines += ["", "## Tilt check: does mu act on the flow as a change of tilt?", "",
                  f"Paired FD in theta (+- {tilted[0]['tilt']['settings']['delta']:g} deg) from the same members as "
                  f"the long mu reference, V over {tilted[0]['tilt']['settings']['relax_tau']:g}-"
                  f"{tilted[0]['tilt']['settings']['relax_tau'] + tilted[0]['tilt']['settings']['average_tau']:g} "
                  "tau. R = (dV/dmu)/(dV/dtheta), the ratio of the two paired "
                  "responses averaged over windows of tau after the change (jackknife over members); with one slow "
                  "variable R is the same in every window and equals the held runs' (dA/dmu)/(dA/dtheta), "
                  "dA/dtheta = g cos theta per degree (gravity's). Then dV/dmu = R dV/dtheta, with dV/dtheta a "
                  "calibration's sweep over angles would supply.", "",
                  "| theta | h | mu | dV/dtheta (1/deg) | cost: tau, wall s | " + " | ".join(
                      f"R, {w['lo']:g}-{w['hi']:g} tau" for w in tilted[0]["tilt"]["R_by_window"]) +
                  " | steady R = FD (long) / dV/dtheta | held R (V held) | held R (profile held) |",
                  "|---|---|---|---|---|" + "---|" * (len(tilted[0]["tilt"]["R_by_window"]) + 3)]
        for p in tilted:
            q = p["tilt"]
            held = [q["held_R"].get(k) for k in ("mean", "profile")]
            lines.append(f"| {p['theta']:g} | {p['h']:g} | {p['mu']:g} | {q['dV_dtheta']:.3f} +- "
                         f"{q['dV_dtheta_se']:.3f} | {q['cost']['tau']:.4g}, {q['cost']['wall_s']:.0f} | " +
                         " | ".join("-" if w["R"] is None else f"{w['R']:.2f} +- {w['se']:.2f}"
                                    for w in q["R_by_window"]) + " | " +
                         (f"{p['fd_long']['fd'] / q['dV_dtheta']:.2f} | " if p["fd_long"] else "- | ") +
                         " | ".join("-" if x is None else f"{x[0]:.2f} +- {x[1]:.2f}" for x in held) + " |")
    for p in summary["points"]:
        lg = p["fd_long"]
        if lg is None:
            continue
        st = lg["settings"]
        lines += ["", f"## Long reference at theta = {p['theta']:g}, h = {p['h']:g}, mu = {p['mu']:g}", "",
                  f"The same paired FD from the same {st['members']} members, V averaged over "
                  f"{st['relax_tau']:g}-{st['relax_tau'] + st['average_tau']:g} tau after the change: "
                  f"**{lg['fd']:.3f} +- {lg['fd_se']:.3f}** ({lg['cost']['tau']:.4g} tau, "
                  f"{lg['cost']['particle_steps']:.3g} particle-steps, {lg['cost']['wall_s']:.0f} s). Member mean of "
                  "(V+ - V-)/(2 delta) per window of tau:", "",
                  "| " + " | ".join(f"{lo:g}-{hi:g}" for lo, hi, _, _ in lg["relaxation"]) + " |",
                  "|" + "---|" * len(lg["relaxation"]),
                  "| " + " | ".join(f"{m:.2f} +- {se:.2f}" for _, _, m, se in lg["relaxation"]) + " |", "",
                  "| estimator | z | rel. diff | sign | 2 sigma | 25% | passed |", "|---|---|---|---|---|---|---|"]
        for name, v in lg["verdicts"].items():
            lines.append(f"| {name} | {v['z']:.2f} | {100 * v['rel_diff']:+.0f}% | {yes(v['sign'])} | "
                         f"{yes(v['within_2sigma'])} | {yes(v['within_25pct'])} | {yes(v['passed'])} |")
    lines += ["", f"Total wall time of this invocation (cached stages count 0): {summary['wall_total_s']:.0f} s.", ""]
    with open(path, "w") as f:
        f.write("\n".join(lines))


def plot(summary, cfg, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.8))
    pts = summary["points"]
    x = np.arange(len(pts))
    labels = [f"{p['theta']:g}°, h={p['h']:g}\nmu={p['mu']:g}" for p in pts]
    ax[0].errorbar(x - 0.2, [p["fd"] for p in pts], [2 * p["fd_se"] for p in pts], fmt="ks",
                   label=f"paired FD, {cfg['relax_tau']:g}-{cfg['relax_tau'] + cfg['average_tau']:g} tau")
    lg = [(k, p["fd_long"]) for k, p in enumerate(pts) if p["fd_long"] is not None]
    if lg:
        ax[0].errorbar([k - 0.27 for k, _ in lg], [q["fd"] for _, q in lg], [2 * q["fd_se"] for _, q in lg], fmt="kD",
                       mfc="w", label=f"paired FD, {cfg['long_relax_tau']:g}-"
                                      f"{cfg['long_relax_tau'] + cfg['long_average_tau']:g} tau")
    shown = list(dict.fromkeys(e["estimator"] for p in pts for e in p["estimators"] if e["method"] != "windowed"))
    for j, label in enumerate(shown):
        rows = [(k, e) for k, p in enumerate(pts) for e in p["estimators"] if e["estimator"] == label]
        ax[0].errorbar([k - 0.1 + 0.3 * j / max(len(shown) - 1, 1) for k, _ in rows], [e["value"] for _, e in rows],
                       [2 * e["se"] for _, e in rows], fmt="o", color=f"C{j}", ms=4, label=label)
    ax[0].axhline(0, color="0.7", lw=0.8)
    ax[0].set_ylim(-8, 2)
    ax[0].set_xticks(x, labels, fontsize=8)
    ax[0].set_ylabel("dV/dmu (d/tau), bars: 2 se (clipped)")
    ax[0].legend(fontsize=6)
    ax[0].set_title("estimates at each operating point")
    for k, p in enumerate(pts):
        windows = p["fd_long"]["relaxation"] if p["fd_long"] else p["fd_relaxation"]
        edges = [w[0] for w in windows] + [windows[-1][1]]
        ax[1].stairs([w[2] for w in windows], edges, baseline=None, color=f"C{k}", lw=1,
                     label=labels[k].replace("\n", " "))
    ax[1].axvspan(cfg["relax_tau"], cfg["relax_tau"] + cfg["average_tau"], color="0.9", zorder=0)
    ax[1].set_xlabel("tau after the change of mu")
    ax[1].set_ylabel("(V+ - V-)/(2 delta), member mean")
    ax[1].set_title("FD relaxation: window means (grey: 25-50 tau)")
    ax[1].legend(fontsize=7)
    for k, p in enumerate(pts):
        by_int = lambda d: {int(k): v for k, v in d.items()}  # JSON keys are strings
        dmu, dv, paired = by_int(p["dA_dmu_by_window"]), by_int(p["dA_dV_by_window"]), by_int(p["paired_by_window"])
        ws = sorted(dmu)
        ratio = [-dmu[w] / dv[w] for w in ws]
        ax[2].plot(np.asarray(ws) * MATERIAL["dt"], ratio, "o-", color=f"C{k}", ms=3)
        tw = sorted(paired)
        ax[2].plot(np.asarray(tw) * MATERIAL["dt"], [paired[w][0] for w in tw], "^--", color=f"C{k}", ms=4)
        ax[2].axhline(p["fd"], color=f"C{k}", ls=":", lw=0.8)
    ax[2].set_xscale("log")
    ax[2].set_ylim(-8, 2)
    ax[2].set_xlabel("window (tau)")
    ax[2].set_ylabel("dV/dmu")
    ax[2].set_title("implicit ratio against window: AD (o), paired (^); dotted: FD")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny end-to-end run (not a validation)")
    ap.add_argument("--points", type=int, nargs="*", help="indices into the point list (default: all)")
    ap.add_argument("--tilt-only", type=int, nargs="*", default=[],
                    help="first run only the tilt check's stages of these points (carried ones), then the rest")
    args = ap.parse_args()
    from jaxdem import backend
    backend.use_cpu_devices(len(os.sched_getaffinity(0)))  # one XLA device per core for the ensembles
    cfg = QUICK if args.quick else FULL
    cache = os.path.join(RESULTS, "cache", "flow_rule_gradients", "quick" if args.quick else "full")
    os.makedirs(cache, exist_ok=True)
    out = (os.path.join("/tmp", "flow_rule_gradients_quick") if args.quick
           else os.path.join(RESULTS, "flow_rule_gradients"))
    points = [cfg["points"][i] for i in args.points] if args.points else cfg["points"]
    t0 = time.perf_counter()
    for i in args.tilt_only:
        tilt_only(cfg, cache, cfg["points"][i])
    results = []
    for point in points:
        t1 = time.perf_counter()
        results.append(estimate_point(cfg, cache, point))
        print(f"{tag(point)}: done in {time.perf_counter() - t1:.0f} s", flush=True)
    summary = summarize(cfg, results, time.perf_counter() - t0)
    if not args.quick:
        summary = merge_earlier(summary, out + ".json")
    summary = add_tilt_rows(cfg, cache, summary)
    with open(out + ".json", "w") as f:
        json.dump(summary, f, indent=1)
    write_markdown(summary, out + ".md")
    plot(summary, cfg, out + ".png")
    print(open(out + ".md").read())


if __name__ == "__main__":
    main()
