"""Gradients of the steady mean velocity V of a chute flow with respect to contact parameters.

V is the mean x velocity of the flowing (mobile) grains in steady flow (d/tau), a long-time
average of a chaotic flow: the derivative of one long trajectory does not estimate dV/dp
(its tangent grows exponentially, and contact onset makes the step map non-smooth;
README, "Measured: gradients of steady chute flow"). Five functions of an ensemble of steady
states (M members of one scene: params and state with a leading member axis, as
`jaxdem.scenes.chute.ensemble` stacks them; each member one compiled `lax.map` iteration):

- `implicit_gradient`: steady-state implicit differentiation of the mean
  momentum balance of the flowing grains. In steady flow their mean acceleration
  A(V, p) = g sin(theta) - (basal traction)/(M_flow) vanishes, so

      dV/dp = -(dA/dp) / (dA/dV),

  both partials measured by forward-mode AD over a short window of W steps from each
  steady state (W dt of a few contact times, shorter than the Lyapunov time): dA/dp with
  the state held, dA/dV by scaling the flowing grains' velocities and spins by (1 + eps)
  at the window start (a faster copy of the same flow) and dividing by dV/deps = V0.
- `paired_implicit_gradient`: the same ratio with both partials from paired central
  differences over a window T of a few tau (longer than the Lyapunov time, where the
  forward-mode tangents of `implicit_gradient` explode, and long enough for the grains'
  structure to follow the perturbation; exact at every T if V relaxes with one rate).
- `windowed_gradient` (the failing baseline): AD of the window mean of V itself. Over a
  short window it measures the response of the acceleration, ~(W dt / 2) dA/dp, not
  dV/dp; over a long one the tangent grows with the Lyapunov rate.
- `held_implicit_gradient`: the same ratio with V (or the whole velocity profile) held
  at its start value by a uniform shift every few steps (`held_accelerations`), A the
  rate of that shift: the slow variable cannot relax while the rest of the flow adapts.
- `paired_difference` (the reference): central finite differences of steady V from runs
  at p + delta and p - delta started from the same states, averaged after a relaxation.
  The tilt angle (THETA) is a parameter too: dV/dtheta, the response to a body force.

experiments/flow_rule_gradients.py validates them against `paired_difference` (its
results table says which passed where). Error bars are one standard error from a
jackknife over the members, or over groups of members (`groups`: e.g. states from one
trajectory, which are correlated).
"""
from __future__ import annotations

import dataclasses
import functools
import time
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import jaxdem as jd
from jaxdem.engine import neighbors as nb

# parameter name -> (Params group, field): the contact parameters a gradient is taken for
PARAMETERS = {"mu": ("tangential", "mu"), "gamma_n": ("normal", "gamma_n"), "k_n": ("normal", "k_n"),
              "mu_roll": ("rolling", "mu_roll")}
# and the tilt angle (degrees), the direction of Params.gravity in the x-z plane
THETA = "theta"


def _group(params, name):
    if name not in PARAMETERS:
        raise ValueError(f"unknown parameter {name!r} (known: {', '.join([*PARAMETERS, THETA])})")
    group, field = PARAMETERS[name]
    sub = getattr(params, group)
    if sub is None:
        raise ValueError(f"{name}: this scene has no {group} parameters")
    return group, field, sub


def parameter(params, name):
    """The value of contact parameter `name` (a key of PARAMETERS) in `params`, or with
    name THETA the tilt angle (degrees) of its gravity g = |g| (sin theta, 0, -cos theta)."""
    if name == THETA:
        g = params.gravity
        return jnp.rad2deg(jnp.arctan2(g[..., 0], -g[..., 2]))
    _, field, sub = _group(params, name)
    return getattr(sub, field)


def with_parameters(params, values: dict):
    """`params` with the contact parameters in `values` (name -> value) replaced (k_t is
    not tied to k_n here: it keeps its value); THETA turns gravity to that tilt (degrees)
    at its magnitude."""
    for name, v in values.items():
        if name == THETA:
            g = params.gravity
            t = jnp.deg2rad(jnp.asarray(v, g.dtype))
            norm = jnp.linalg.norm(g, axis=-1)
            params = params.replace(gravity=jnp.stack([norm * jnp.sin(t), jnp.zeros_like(norm), -norm * jnp.cos(t)],
                                                      axis=-1))
            continue
        group, field, sub = _group(params, name)
        old = getattr(sub, field)
        params = params.replace(**{group: dataclasses.replace(sub, **{field: jnp.asarray(v, old.dtype)})})
    return params


def mean_vx(state):
    """Mean x velocity of the mobile grains (d/tau), scalar."""
    mobile = ~state.frozen
    return jnp.sum(jnp.where(mobile, state.velocity[:, 0], 0.0)) / jnp.maximum(jnp.sum(mobile), 1)


def scale_flow(state, factor):
    """The state with the mobile grains' velocities and angular velocities times `factor`."""
    f = jnp.where(state.frozen, 1.0, factor)[:, None]
    changes = dict(velocity=state.velocity * f)
    if state.angular_velocity is not None:
        changes["angular_velocity"] = state.angular_velocity * f
    return state.replace(**changes)


def _overflow(state):
    return state.neighbor.error.code if state.neighbor is not None else jnp.zeros((), jnp.int32)


def _check_overflow(codes, what):
    if int(np.bitwise_or.reduce(np.asarray(codes).reshape(-1))) & nb.OVERFLOW_BITS:
        raise RuntimeError(f"{what}: a neighbour list overflowed inside the fixed-capacity window; "
                           "grow the members' lists (jaxdem.run) before differentiating")


@functools.partial(jax.jit, static_argnames=("scene", "names", "window"))
def acceleration_responses(scene, params, state, names: tuple, window: int):
    """Per member: V0 (d/tau), A = (V(W) - V0)/(W dt) (d/tau^2), dA/dp for each name and
    dA/deps for the flow scaled by (1 + eps) at the start (forward mode, state held).

    Args: params, state with a leading member axis (M members); window W in steps.
    Returns: dict of V0 (M,), A (M,), dA_dp (M, len(names)), dA_deps (M,), and the
      neighbour error codes (M,).
    """
    def member(ps):
        p, s = ps
        dt = p.dt

        def accel(x):
            q = with_parameters(p, {n: x[i] for i, n in enumerate(names)})
            start = scale_flow(s, 1.0 + x[-1])
            final, _ = jd.rollout(scene, q, start, window)
            a = (mean_vx(final) - mean_vx(start)) / (window * dt)
            return a, (a, _overflow(final))

        x0 = jnp.stack([parameter(p, n) for n in names] + [jnp.zeros_like(dt)])
        jac, (a, code) = jax.jacfwd(accel, has_aux=True)(x0)
        return dict(V0=mean_vx(s), A=a, dA_dp=jac[:-1], dA_deps=jac[-1], code=code)

    return jax.lax.map(member, (params, state))


@functools.partial(jax.jit, static_argnames=("scene", "names", "window"))
def window_mean_responses(scene, params, state, names: tuple, window: int):
    """Per member: the window mean of V over W steps (sampled after every step, d/tau)
    and its derivative in each name by forward mode (state held). Returns dict of
    V_window (M,), dV_dp (M, len(names)), code (M,)."""
    def member(ps):
        p, s = ps

        def vbar(x):
            q = with_parameters(p, {n: x[i] for i, n in enumerate(names)})
            final, v = jd.rollout(scene, q, s, window, observe=mean_vx)
            return jnp.mean(v), (jnp.mean(v), _overflow(final))

        x0 = jnp.stack([parameter(p, n) for n in names])
        jac, (v, code) = jax.jacfwd(vbar, has_aux=True)(x0)
        return dict(V_window=v, dV_dp=jac, code=code)

    return jax.lax.map(member, (params, state))


def jackknife(stat, columns: Sequence[np.ndarray], groups=None):
    """Value and jackknife standard error of `stat(*means)`, the means of `columns`
    (arrays with the member axis first) over the members; leave-one-group-out when
    `groups` (one label per member) is given. Returns (value, standard error); the
    error is NaN with fewer than 2 groups."""
    columns = [np.asarray(c, float) for c in columns]
    n = len(columns[0])
    labels = np.arange(n) if groups is None else np.asarray(groups)
    if labels.shape != (n,):
        raise ValueError(f"groups must give one label per member ({n}), got shape {labels.shape}")
    value = stat(*[c.mean(axis=0) for c in columns])
    unique = np.unique(labels)
    if len(unique) < 2:
        return value, np.full_like(np.asarray(value, float), np.nan)
    loo = np.stack([stat(*[c[labels != g].mean(axis=0) for c in columns]) for g in unique])
    k = len(unique)
    return value, np.sqrt((k - 1) / k * np.sum((loo - loo.mean(axis=0)) ** 2, axis=0))


@dataclasses.dataclass(frozen=True)
class FlowGradient:
    """An ensemble estimate of dV/dp (d/tau per unit of p).

    Attributes:
      method: "implicit", "paired_implicit", "windowed" or "paired_fd".
      names: the parameters; value, sem: dicts name -> estimate and one standard error.
      members: per-member arrays (numpy) the estimate is made of.
      steps: time steps simulated per member (all evaluations; forward-mode tangents
        are carried along the same steps); simulated_tau = steps * dt summed over members.
      particle_steps: mobile grains x steps, summed over members and evaluations.
      wall_s: wall-clock seconds of the call (compilation included).
      settings: the window / delta / averaging that define the estimate.
    """

    method: str
    names: tuple
    value: dict
    sem: dict
    members: dict
    steps: int
    simulated_tau: float
    particle_steps: int
    wall_s: float
    settings: dict


def _n_mobile(state):
    frozen = np.asarray(state.frozen)
    return int(np.sum(~frozen[0])) if frozen.ndim == 2 else int(np.sum(~frozen))


def _dt(params):
    return float(np.asarray(params.dt).reshape(-1)[0])


def implicit_gradient(scene, params, state, names=("mu",), window: int = 50, groups=None) -> FlowGradient:
    """dV/dp = -(dA/dp)/(dA/dV) (steady-state implicit differentiation), ratio of the
    ensemble means of the per-member responses (`acceleration_responses` over a window
    of `window` steps), dA/dV = (dA/deps)/V0; jackknife error over members or `groups`.

    Args: scene; params, state with a leading member axis (M steady states); names:
      parameters (keys of PARAMETERS).
    """
    names = tuple(names)
    t0 = time.perf_counter()
    r = jax.tree.map(np.asarray, acceleration_responses(scene, params, state, names, window))
    wall = time.perf_counter() - t0
    _check_overflow(r["code"], "implicit_gradient")
    dA_dV = r["dA_deps"] / r["V0"]
    value, sem = jackknife(lambda num, den: -num / den, [r["dA_dp"], dA_dV], groups)
    m = len(r["V0"])
    members = dict(V0=r["V0"], A=r["A"], dA_dp=r["dA_dp"], dA_dV=dA_dV)
    return FlowGradient("implicit", names, dict(zip(names, value.tolist())), dict(zip(names, sem.tolist())),
                        members, window, m * window * _dt(params), m * window * _n_mobile(state), wall,
                        dict(window=window, window_tau=window * _dt(params), members=m))


def windowed_gradient(scene, params, state, names=("mu",), window: int = 50, groups=None) -> FlowGradient:
    """The baseline: d/dp of the window mean of V over `window` steps by AD from each
    state, averaged over the members (jackknife error). Not an estimate of dV/dp: over a
    short window it is ~(W dt / 2) dA/dp."""
    names = tuple(names)
    t0 = time.perf_counter()
    r = jax.tree.map(np.asarray, window_mean_responses(scene, params, state, names, window))
    wall = time.perf_counter() - t0
    _check_overflow(r["code"], "windowed_gradient")
    value, sem = jackknife(lambda g: g, [r["dV_dp"]], groups)
    m = len(r["V_window"])
    return FlowGradient("windowed", names, dict(zip(names, value.tolist())), dict(zip(names, sem.tolist())),
                        dict(V_window=r["V_window"], dV_dp=r["dV_dp"]), window, m * window * _dt(params),
                        m * window * _n_mobile(state), wall,
                        dict(window=window, window_tau=window * _dt(params), members=m))


def paired_difference(scene, params, state, name: str = "mu", delta: float = 0.05, relax_steps: int = 10_000,
                      average_steps: int = 20_000, sample_every: int = 500, groups=None,
                      chunk: Optional[int] = None) -> FlowGradient:
    """Paired ensemble central finite difference of steady V: every member runs at
    p + delta and at p - delta from its own state (2M runs, one compiled ensemble via
    `jaxdem.run`), V sampled every `sample_every` steps; each run's V is the mean over
    the `average_steps` after the first `relax_steps` (the relaxation to the new steady
    flow). dV/dp = mean over members of (V+ - V-)/(2 delta); jackknife error.

    Returns a FlowGradient whose members hold V_plus, V_minus (M,) and the series
    series_plus, series_minus (M, samples) with their times t (tau after the change).
    """
    if relax_steps % sample_every or average_steps % sample_every or average_steps < sample_every:
        raise ValueError("relax_steps and average_steps must be multiples of sample_every (average_steps > 0)")
    m = int(np.asarray(state.position).shape[0])
    p0 = np.asarray(parameter(params, name))
    both = jax.tree.map(lambda a: jnp.concatenate([a, a]), params)
    both = with_parameters(both, {name: jnp.concatenate([jnp.asarray(p0 + delta), jnp.asarray(p0 - delta)])})
    states = jax.tree.map(lambda a: jnp.concatenate([a, a]), state)
    n = relax_steps + average_steps
    t0 = time.perf_counter()
    _, v, _ = jd.run(scene, both, states, n, observe=mean_vx, observe_every=sample_every,
                     chunk=chunk or min(n, 20 * sample_every), ensemble=True, keep_observations=True)
    wall = time.perf_counter() - t0
    v = np.asarray(v).T  # (2M, samples)
    first = relax_steps // sample_every
    v_plus, v_minus = v[:m, first:].mean(axis=1), v[m:, first:].mean(axis=1)
    value, sem = jackknife(lambda d: d / (2 * delta), [v_plus - v_minus], groups)
    dt = _dt(params)
    members = dict(V_plus=v_plus, V_minus=v_minus, series_plus=v[:m], series_minus=v[m:],
                   t=dt * sample_every * np.arange(1, v.shape[1] + 1))
    return FlowGradient("paired_fd", (name,), {name: float(value)}, {name: float(sem)}, members, 2 * n,
                        2 * m * n * dt, 2 * m * n * _n_mobile(state), wall,
                        dict(delta=delta, relax_tau=relax_steps * dt, average_tau=average_steps * dt, members=m))


def paired_implicit_gradient(scene, params, state, name: str = "mu", delta: float = 0.05, eps: float = 0.1,
                             window_steps: int = 6400, sample_every: int = 400, windows=None,
                             groups=None) -> FlowGradient:
    """dV/dp = -(dA/dp)/(dA/dV) with both partials from paired central differences over
    a window T of several tau (beyond the Lyapunov time, where tangents explode, and
    over the grains' structural relaxation): every member runs at p +- delta and with
    its mobile grains' velocities and spins scaled by 1 +- eps (4M runs, one ensemble);
    with Vbar the mean of V over (0, T] (samples every `sample_every` steps),
      num = (Vbar(p + delta) - Vbar(p - delta)) / (2 delta),
      den = (Vbar(1 + eps) - Vbar(1 - eps)) / (2 eps V0) - 1,
    dV/dp = -<num>/<den> (ratio of ensemble means, jackknife error). If V relaxes
    towards its steady value with one rate lambda (dV/dt = A, dA/dV = -lambda), num =
    (dA/dp) f(T) and den = -lambda f(T) with the same f, so the ratio is dV/dp at every T.

    Args: windows: window lengths in steps (multiples of sample_every, at most
      window_steps) at which the ratio is also reported (settings["by_window"]).
    """
    if window_steps % sample_every:
        raise ValueError("window_steps must be a multiple of sample_every")
    m = int(np.asarray(state.position).shape[0])
    p0 = np.asarray(parameter(params, name))
    four = jax.tree.map(lambda a: jnp.concatenate([a] * 4), params)
    four = with_parameters(four, {name: jnp.concatenate([jnp.asarray(p0 + delta), jnp.asarray(p0 - delta),
                                                         jnp.asarray(p0), jnp.asarray(p0)])})
    factors = jnp.concatenate([jnp.ones(2 * m), jnp.full(m, 1.0 + eps), jnp.full(m, 1.0 - eps)])
    states = jax.vmap(scale_flow)(jax.tree.map(lambda a: jnp.concatenate([a] * 4), state), factors)
    v0 = np.asarray(jax.vmap(mean_vx)(state))
    t0 = time.perf_counter()
    _, v, _ = jd.run(scene, four, states, window_steps, observe=mean_vx, observe_every=sample_every,
                     chunk=min(window_steps, 20 * sample_every), ensemble=True, keep_observations=True)
    wall = time.perf_counter() - t0
    v = np.asarray(v).T  # (4M, samples)
    vbar = np.cumsum(v, axis=1) / np.arange(1, v.shape[1] + 1)  # mean over (0, T] for every T
    num = (vbar[:m] - vbar[m:2 * m]) / (2 * delta)
    den = (vbar[2 * m:3 * m] - vbar[3 * m:]) / (2 * eps * v0[:, None]) - 1.0
    ratio = lambda a, b: -a / b
    value, sem = jackknife(ratio, [num[:, -1], den[:, -1]], groups)
    by_window = {}
    for w in windows or ():
        k = w // sample_every - 1
        by_window[int(w)] = tuple(float(x) for x in jackknife(ratio, [num[:, k], den[:, k]], groups))
    dt = _dt(params)
    return FlowGradient("paired_implicit", (name,), {name: float(value)}, {name: float(sem)},
                        dict(V0=v0, num=num[:, -1], den=den[:, -1], series=v,
                             t=dt * sample_every * np.arange(1, v.shape[1] + 1)),
                        4 * window_steps, 4 * m * window_steps * dt, 4 * m * window_steps * _n_mobile(state), wall,
                        dict(delta=delta, eps=eps, window=window_steps, window_tau=window_steps * dt, members=m,
                             by_window=by_window))


def hold_mean_vx(state, target):
    """The state with the mobile grains' x velocities shifted by one constant so that
    their mean is `target` (d/tau), and that shift (d/tau, scalar)."""
    shift = target - mean_vx(state)
    vx = state.velocity[:, 0] + jnp.where(state.frozen, 0.0, shift)
    return state.replace(velocity=state.velocity.at[:, 0].set(vx)), shift


def _slabs(state, dz, n_slabs):
    """One-hot slab of every mobile grain (N, n_slabs): slabs [k dz, (k + 1) dz) in z,
    the grains above the last in the last; frozen grains in none."""
    k = jnp.clip(jnp.floor(state.position[:, 2] / dz).astype(jnp.int32), 0, n_slabs - 1)
    return (k[:, None] == jnp.arange(n_slabs)) & ~state.frozen[:, None]


def _slab_mean_vx(state, dz, n_slabs):
    """(slab one-hot (N, n_slabs), grains per slab, mean x velocity per slab; 0 where empty)."""
    one = _slabs(state, dz, n_slabs)
    count = one.sum(axis=0)
    return one, count, (one * state.velocity[:, 0:1]).sum(axis=0) / jnp.maximum(count, 1)


def velocity_profile(state, dz: float, n_slabs: int):
    """Mean x velocity of the mobile grains per slab of `dz` (d) from z = 0, (n_slabs,)
    in d/tau; an empty slab takes the value of the nearest occupied slab below it (above
    it, under the lowest), so that a grain entering it is held to its neighbours' flow."""
    _, count, mean = _slab_mean_vx(state, dz, n_slabs)
    index = jnp.arange(n_slabs)
    below = jax.lax.cummax(jnp.where(count > 0, index, -1))
    first = jnp.argmax(count > 0)
    return mean[jnp.where(below >= 0, below, first)]


def hold_profile(state, target, dz: float):
    """The state with each slab's mobile grains' x velocities shifted by one constant so
    that the slab's mean is `target` (n_slabs,) (`velocity_profile`'s slabs), and the mean
    shift of the mobile grains (d/tau, scalar: the change of V)."""
    one, _, mean = _slab_mean_vx(state, dz, target.shape[0])
    shift = (one * (target - mean)).sum(axis=1)  # per grain; 0 for frozen grains
    held = state.replace(velocity=state.velocity.at[:, 0].set(state.velocity[:, 0] + shift))
    return held, jnp.sum(shift) / jnp.maximum(jnp.sum(~state.frozen), 1)


@functools.partial(jax.jit, static_argnames=("scene", "segments", "hold_every", "dz"))
def held_accelerations(scene, params, state, target, segments: int, hold_every: int, dz: Optional[float] = None):
    """Runs every member with its flow held: after each `hold_every` steps the mobile
    grains' x velocities are shifted back to the target, by one constant (dz None:
    `hold_mean_vx`, target (M,) the mean V) or one per slab of dz (`hold_profile`, target
    (M, n_slabs) the velocity profile). The held flow's mean acceleration over a segment,
    A = -(mean shift) / (hold_every dt), is what the basal traction and gravity would do to
    V if it were free.

    Args: params, state with a leading member axis (M members); target in d/tau.
    Returns: (final state, A (segments, M) in d/tau^2, neighbour error codes (M,)).
    """
    hold = hold_mean_vx if dz is None else functools.partial(hold_profile, dz=dz)

    def segment(s, _):
        s, _ = jd.rollout(scene, params, s, hold_every, ensemble=True)
        s, shift = jax.vmap(hold)(s, target)
        return s, -shift / (hold_every * params.dt)

    final, accel = jax.lax.scan(segment, state, None, length=segments)
    return final, accel, jax.vmap(_overflow)(final)


def held_implicit_gradient(scene, params, state, names=("mu",), rel_delta: float = 0.2, theta_delta: float = 0.5,
                           eps: float = 0.1,
                           window_steps: int = 16_000, settle_steps: int = 3200, hold_every: int = 16,
                           dz: Optional[float] = None, windows=None, groups=None) -> FlowGradient:
    """dV/dp = -(dA/dp)/(dA/dV) with the slow variable held: every member runs with its
    mean flow velocity V held at its start value V0 (`held_accelerations`) at
    p +- rel_delta p for each name (THETA: +- theta_delta degrees) and, at p, held at
    V0 (1 +- eps) (its velocities and spins scaled to match at the start); 2 len(names)
    + 2 runs per member, one ensemble. The premise: holding V stops the slow relaxation
    of V itself (the free paired differences need 50-100 tau), so that the held flow's
    other variables settle in a few tau (measured: dA/dV still fades over 16 tau;
    experiments/results/flow_rule_gradients.md). A is the held flow's mean acceleration
    averaged over (settle_steps, window_steps]:
      dA/dp = (A(p + delta) - A(p - delta)) / (2 delta),
      dA/dV = (A(V0 (1 + eps)) - A(V0 (1 - eps))) / (2 eps V0),
    ratio of ensemble means, jackknife error over members or `groups`. With `dz` the
    whole velocity profile is held instead (per slab of dz from z = 0: `hold_profile`; the
    scaled runs hold the start profile times 1 +- eps): no slow shape mode either, and
    dA/dV is the response to scaling the profile as a whole (a Bagnold flow's response to
    a change of its inertial number).

    Args: windows: (settle, end) step pairs (multiples of hold_every) at which the ratio and
      its parts are also reported (settings["by_window"]: a list of dicts), to show whether
      it has stopped moving.
    Returns: FlowGradient; members hold V0, dA_dp (M, len(names)), dA_dV (M,) and the
      held accelerations A (runs, samples, M) with their times t (tau after the start).
    """
    names = tuple(names)
    if window_steps % hold_every or settle_steps % hold_every or not 0 <= settle_steps < window_steps:
        raise ValueError("window_steps and settle_steps must be multiples of hold_every, 0 <= settle < window")
    m = int(np.asarray(state.position).shape[0])
    runs, factors = [], []
    def step_of(n):  # (M,) per member
        p0 = np.asarray(parameter(params, n))
        return np.full_like(p0, theta_delta) if n == THETA else rel_delta * p0
    for n in names:
        p0, step = np.asarray(parameter(params, n)), step_of(n)
        for sign in (1.0, -1.0):
            runs.append(with_parameters(params, {n: jnp.asarray(p0 + sign * step)}))
            factors.append(1.0)
    runs += [params, params]
    factors += [1.0 + eps, 1.0 - eps]
    n_runs = len(runs)
    all_params = jax.tree.map(lambda *a: jnp.concatenate(a), *runs)
    scale = jnp.asarray(np.repeat(factors, m), state.velocity.dtype)
    all_state = jax.vmap(scale_flow)(jax.tree.map(lambda a: jnp.concatenate([a] * n_runs), state), scale)
    v0 = np.asarray(jax.vmap(mean_vx)(state))
    if dz is None:
        start = v0
    else:
        mobile_top = np.where(np.asarray(state.frozen), -np.inf, np.asarray(state.position[..., 2])).max()
        n_slabs = int(np.ceil(mobile_top / dz)) + 2
        start = np.asarray(jax.vmap(lambda s: velocity_profile(s, dz, n_slabs))(state))  # (M, n_slabs)
    scale_of = np.repeat(factors, m).reshape((-1,) + (1,) * (start.ndim - 1))
    target = jnp.asarray(np.concatenate([start] * n_runs) * scale_of, state.velocity.dtype)
    t0 = time.perf_counter()
    _, accel, code = held_accelerations(scene, all_params, all_state, target, window_steps // hold_every,
                                        hold_every, dz)
    accel = np.asarray(accel, float).T.reshape(n_runs, m, -1)  # (runs, M, segments)
    wall = time.perf_counter() - t0
    _check_overflow(code, "held_implicit_gradient")
    dt = _dt(params)
    deltas = np.stack([step_of(n) for n in names], axis=-1)  # (M, names)

    def parts(lo, hi):
        a = accel[:, :, lo // hold_every:hi // hold_every].mean(axis=2)  # (runs, M)
        dA_dp = np.stack([(a[2 * i] - a[2 * i + 1]) for i in range(len(names))], axis=-1) / (2 * deltas)
        dA_dV = (a[-2] - a[-1]) / (2 * eps * v0)
        return dA_dp, dA_dV

    ratio = lambda num, den: -num / den
    dA_dp, dA_dV = parts(settle_steps, window_steps)
    value, sem = jackknife(ratio, [dA_dp, dA_dV], groups)
    by_window = []
    for lo, hi in windows or ():
        num, den = parts(lo, hi)
        v, se = jackknife(ratio, [num, den], groups)
        by_window.append(dict(settle=int(lo), end=int(hi), value=np.atleast_1d(v).tolist(),
                              sem=np.atleast_1d(se).tolist(), dA_dp=num.mean(axis=0).tolist(),
                              dA_dp_sem=(num.std(axis=0, ddof=1) / np.sqrt(m)).tolist(), dA_dV=float(den.mean()),
                              dA_dV_sem=float(den.std(ddof=1) / np.sqrt(m))))
    steps = n_runs * window_steps
    return FlowGradient("held_implicit", names, dict(zip(names, np.atleast_1d(value).tolist())),
                        dict(zip(names, np.atleast_1d(sem).tolist())),
                        dict(V0=v0, dA_dp=dA_dp, dA_dV=dA_dV, A=np.swapaxes(accel, 1, 2),
                             t=dt * hold_every * np.arange(1, accel.shape[2] + 1)),
                        steps, m * steps * dt, m * steps * _n_mobile(state), wall,
                        dict(rel_delta=rel_delta, theta_delta=theta_delta, eps=eps, window=window_steps,
                             settle=settle_steps, window_tau=window_steps * dt, settle_tau=settle_steps * dt,
                             hold_every=hold_every, hold="mean" if dz is None else "profile", dz=dz, members=m,
                             by_window=by_window))
