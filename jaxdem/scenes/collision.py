"""Binary collisions: two spheres, or a sphere on a flat wall, and what they measure.

`collision_setup` builds the scene; `measure` is jittable and differentiable in every
parameter (with `contact_edges="window"` the contact forces are weighted by their
impulse window, so e_n and t_c are smooth in k_n, gamma_n, ...; the default "sampled"
edges leave a sawtooth of period dt in them: README, "Known limitations"); `collide` is
the host-level call that the CLI uses. Definitions (n: unit normal from partner to sphere 0 at entry/exit;
v: relative velocity of the centres; c: contact-point velocity
v - (R_0 w_0 + R_1 w_1) x n; subscript t: tangential part, t-hat its incoming direction):
  e_n = -(v_after . n_exit) / (v_before . n_entry)
  t_c = t_exit - t_entry (tau): where the force-free straight flights before and after
        the collision reach zero overlap
  e_t = -(c_t,after . t-hat) / |c_t,before|   (+1: tangential reversal, 0: rolling)
  rebound_angle = atan2(v_after . t-hat, v_after . n_exit) in degrees from the normal
  vt_ratio = (v_after . t-hat) / |v_t,before|   (centre velocity)
  spin_out = w_0,after . (n_entry x t-hat) (rad/tau; the sense of `omega`: R w = v_t
             for rolling without slip)
  max_overlap: the peak of the parabola through the largest sampled overlap and its
             two neighbours (third order in dt, smooth in the parameters)
e_t, vt_ratio, spin_out and rebound_angle's sign need an incoming tangential velocity
(t-hat is along it, or along the contact-point slip if the centres have none): they are
None (NaN in `measure`) for a head-on impact without spin, and rebound_angle is 0 there.
A tangential part within round-off of the velocity (|v_t| <= 64 eps |v|, eps of the
dtype: what the normal's own rounding leaves) counts as none.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import validate as V
from ..engine.integrate import step
from ..params import Params, make_params
from ..scene import PlaneWall, Scene
from ..engine.rollout import init_state
from ..state import State


class Collision(NamedTuple):
    scene: Scene
    params: Params
    state: State
    n_steps: int
    wall: bool


def collision_setup(model="hooke", k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5,
                    v_normal=1.0, v_tangential=0.0, omega=0.0, radius_ratio=1.0, dt=1e-4,
                    wall=False, friction=True, tangential_damping=True, limit_damping=False,
                    integrator="extrapolated",
                    contact_edges="sampled", force_dt=False, entry_phase=0.5, rolling=None, twisting=None,
                    resistance=None) -> Collision:
    """Builds a collision of sphere 0 (d = 1, m = 1) with sphere 1 (radius ratio
    R_1/R_0, same density, at rest) or with the wall z = 0.

    Args:
      v_normal: approach speed along the normal (d/tau), > 0.  v_tangential: tangential
      speed of sphere 0 (d/tau).  omega: spin of sphere 0 (rad/tau) about the axis
      normal x tangent (z for spheres, y for the wall; + reduces contact-point slip).
      friction: a frictional scene (tangential history spring with the Coulomb cap mu,
      rotation); False: normal forces only. Asked for, never inferred from mu (mu = 0
      with friction is a frictional scene without sliding resistance, as LAMMPS's
      xmu = 0).  tangential_damping: the gamma_t dashpot exists
      (`Scene.tangential_damping`; False needs gamma_t = 0).  entry_phase: fraction of a
      step at which the contact starts (the gap is entry_phase * dt * v_normal).
      rolling, twisting: the scene's resistance sub-models (`Scene`); resistance: their
      parameters (k_roll, ...; `make_params`).
    """
    V.check_range("v_normal", v_normal, 0.0, low_open=True)
    V.check_finite("v_tangential", v_tangential)
    V.check_finite("omega", omega)
    V.check_range("radius_ratio", radius_ratio, 0.0, 1e3, low_open=True)
    V.check_range("entry_phase", entry_phase, 0.0, 1.0, low_open=True)
    r0 = 0.5
    r1 = 0.5 * radius_ratio
    walls = (PlaneWall((0.0, 0.0, 1.0)),) if wall else ()
    d_max = 1.0 if wall else 2 * max(r0, r1)
    scene = Scene(box=(1e3, 1e3, 1e3), boundary="free", normal=model, friction=friction,
                  tangential_damping=tangential_damping, limit_damping=limit_damping, walls=walls, max_diameter=d_max,
                  skin=0.1 * d_max,
                  neighbor_method="all_pairs", integrator=integrator, contact_edges=contact_edges,
                  rolling=rolling, twisting=twisting)
    params = make_params(scene, k_n=k_n, gamma_n=gamma_n, k_t=k_t, gamma_t=gamma_t, mu=mu, dt=dt,
                         gravity=(0.0, 0.0, 0.0), **(resistance or {}))
    gap = entry_phase * dt * v_normal
    if wall:
        position = [[0.0, 0.0, r0 + gap]]
        velocity = [[v_tangential, 0.0, -v_normal]]
        spin = [[0.0, omega, 0.0]]
        radius, m_eff = [r0], 1.0
    else:
        position = [[0.0, 0.0, 0.0], [r0 + r1 + gap, 0.0, 0.0]]
        velocity = [[v_normal, v_tangential, 0.0], [0.0, 0.0, 0.0]]
        spin = [[0.0, 0.0, -omega], [0.0, 0.0, 0.0]]
        radius = [r0, r1]
        m1 = radius_ratio ** 3
        m_eff = m1 / (1.0 + m1)
    state = init_state(scene, params, np.asarray(position), np.asarray(radius), velocity=np.asarray(velocity),
                       angular_velocity=np.asarray(spin), force_dt=force_dt, overlap_tolerance=0.0)
    r_eff = r0 if wall else r0 * r1 / (r0 + r1)
    t_c = float(V.contact_time(scene, float(k_n), float(gamma_n), m_eff, r_eff=r_eff, impact_speed=v_normal))
    overdamped = model == "hooke" and gamma_n ** 2 / 4 >= k_n / m_eff
    n_steps = int(math.ceil((gap / v_normal + (20.0 if overdamped else 3.0) * t_c) / dt)) + 20
    return Collision(scene, params, state, n_steps, wall)


def impact_state(col: Collision, dt, v_normal, v_tangential=0.0, omega=0.0, entry_phase=0.5) -> State:
    """`col.state` with sphere 0 approaching at normal speed `v_normal` and tangential
    speed `v_tangential` (d/tau), spin `omega` (rad/tau, the sense of `collision_setup`),
    from a gap entry_phase * dt * v_normal: the layout of `collision_setup`, as a
    traceable function of the conditions (calibration maps it over table rows).
    Nothing else changes: the collision starts out of contact, so the stored zero
    forces and history stay valid."""
    s = col.state
    gap = entry_phase * dt * v_normal
    zero = jnp.zeros_like(gap)
    r = s.radius
    if col.wall:
        position = jnp.stack([zero, zero, r[0] + gap])[None]
        velocity = jnp.stack([v_tangential + zero, zero, -v_normal + zero])[None]
        spin = jnp.stack([zero, omega + zero, zero])[None]
    else:
        position = jnp.stack([jnp.zeros(3, gap.dtype), jnp.stack([r[0] + r[1] + gap, zero, zero])])
        velocity = jnp.stack([jnp.stack([v_normal + zero, v_tangential + zero, zero]), jnp.zeros(3, gap.dtype)])
        spin = jnp.stack([jnp.stack([zero, zero, -omega + zero]), jnp.zeros(3, gap.dtype)])
    changes = dict(position=position.astype(s.position.dtype), velocity=velocity.astype(s.velocity.dtype))
    if s.position_residual is not None:
        changes["position_residual"] = (position - changes["position"].astype(position.dtype)).astype(
            s.position.dtype)
    if s.angular_velocity is not None:
        changes["angular_velocity"] = spin.astype(s.angular_velocity.dtype)
    return s.replace(**changes)


def _peak(samples):
    """Peak of the parabola through the largest sample and its two neighbours."""
    k = jnp.clip(jnp.argmax(samples), 1, samples.shape[0] - 2)
    a, b, c = samples[k - 1], samples[k], samples[k + 1]
    curv = a - 2.0 * b + c
    concave = curv < 0
    vertex = b - 0.125 * (c - a) ** 2 / jnp.where(concave, curv, -1.0)
    return jnp.where(concave, vertex, jnp.max(samples))


def _separation(col: Collision, state: State):
    """Height of sphere 0's centre above the wall, or the branch vector x_0 - x_1 (d), of
    the exact positions: with compensated positions (`State.position_residual`) the
    difference of the stored positions plus the difference of their residuals."""
    x, res = state.position, state.position_residual
    if col.wall:
        return x[0, 2] if res is None else x[0, 2] + res[0, 2]
    return x[0] - x[1] if res is None else (x[0] - x[1]) + (res[0] - res[1])


def _frame(col: Collision, state: State):
    """Overlap, normal, relative centre velocity and contact-point velocity."""
    x, v = state.position, state.velocity
    w = state.angular_velocity
    r = state.radius
    if col.wall:
        n = jnp.array([0.0, 0.0, 1.0], x.dtype)
        overlap = r[0] - _separation(col, state)
        vrel = v[0]
        rw = r[0] * w[0] if w is not None else jnp.zeros(3, x.dtype)
    else:
        d = _separation(col, state)
        dist = jnp.sqrt(jnp.sum(d * d))
        n = d / dist
        overlap = r[0] + r[1] - dist
        vrel = v[0] - v[1]
        rw = r[0] * w[0] + r[1] * w[1] if w is not None else jnp.zeros(3, x.dtype)
    c = vrel - jnp.cross(rw, n)
    return overlap, n, vrel, c


def _touch_time(col: Collision, state: State, entering: bool):
    """Time (tau, relative to `state`) at which straight-line motion of the centres from
    `state` brings the overlap to 0: the first root when entering, the last when leaving."""
    v, r = state.velocity, state.radius
    if col.wall:
        return (r[0] - _separation(col, state)) / v[0, 2]
    d, u = _separation(col, state), v[0] - v[1]
    s = r[0] + r[1]
    a, b, c = jnp.dot(u, u), jnp.dot(d, u), jnp.dot(d, d) - s * s
    disc = b * b - a * c
    ok = (disc > 0) & (a > 0)
    root = jnp.sqrt(jnp.where(ok, disc, 1.0))
    tau = (-b - root) / jnp.where(ok, a, 1.0) if entering else (-b + root) / jnp.where(ok, a, 1.0)
    return jnp.where(ok, tau, jnp.nan)


def measure(col: Collision, params: Params = None, state: State = None):
    """Runs the collision and returns e_n, t_c, e_t, rebound_angle, max_overlap, separated.

    Jittable and differentiable in `params` (and `state`); n_steps is static.
    """
    params = col.params if params is None else params
    state = col.state if state is None else state
    scene = col.scene

    def body(s, _):
        s = step(scene, params, s)
        return s, _frame(col, s)[0]

    final, overlaps = jax.lax.scan(body, state, None, length=col.n_steps)
    overlaps = jnp.concatenate([_frame(col, state)[0][None], overlaps])
    touching = overlaps > 0
    k_in = jnp.argmax(touching)
    after = touching | (jnp.arange(touching.shape[0]) < k_in)
    separated = jnp.any(touching) & jnp.any(~after)
    # Contact entry and exit: where the force-free straight flights before and after the
    # collision (exact for the integrator) reach overlap 0. Interpolating sampled
    # overlaps instead adds an O(dt^2) phase-dependent error whose derivative in the
    # parameters is O(dt).
    t_in = _touch_time(col, state, entering=True)
    t_out = col.n_steps * params.dt + _touch_time(col, final, entering=False)
    t_c = t_out - t_in
    _, n_in, v_in, c_in = _frame(col, state)
    _, n_out, v_out, c_out = _frame(col, final)
    e_n = -jnp.dot(v_out, n_out) / jnp.dot(v_in, n_in)
    round_off = (64.0 * jnp.finfo(v_in.dtype).eps) ** 2  # relative |v_t|^2 the normal's rounding leaves
    c_t_in = c_in - jnp.dot(c_in, n_in) * n_in
    c_t_mag2 = jnp.sum(c_t_in ** 2)
    has_t = c_t_mag2 > round_off * jnp.sum(c_in ** 2)
    c_t_mag = jnp.sqrt(jnp.where(has_t, c_t_mag2, 1.0))
    t_hat = jnp.where(has_t, c_t_in / c_t_mag, 0.0)
    v_t_in = v_in - jnp.dot(v_in, n_in) * n_in
    v_t_mag2 = jnp.sum(v_t_in ** 2)
    has_v_t = v_t_mag2 > round_off * jnp.sum(v_in ** 2)
    # the rebound angle is signed along the incoming centre velocity (contact-point slip if none)
    t_ref = jnp.where(has_v_t, v_t_in / jnp.sqrt(jnp.where(has_v_t, v_t_mag2, 1.0)), t_hat)
    e_t = jnp.where(has_t, -jnp.dot(c_out, t_hat) / c_t_mag, jnp.nan)
    rebound = jnp.degrees(jnp.arctan2(jnp.dot(v_out, t_ref), jnp.dot(v_out, n_out)))
    vt_ratio = jnp.where(has_v_t, jnp.dot(v_out, t_ref) / jnp.sqrt(jnp.where(has_v_t, v_t_mag2, 1.0)), jnp.nan)
    w_out = final.angular_velocity
    spin_out = (jnp.where(has_t | has_v_t, jnp.dot(w_out[0], jnp.cross(n_in, t_ref)), jnp.nan)
                if w_out is not None else jnp.nan)
    return dict(e_n=e_n, t_c=t_c, e_t=e_t, rebound_angle=rebound, vt_ratio=vt_ratio, spin_out=spin_out,
                max_overlap=_peak(overlaps), separated=separated)


def collide(**kwargs) -> dict:
    """Host call: `collision_setup(**kwargs)`, `measure`, plain floats (e_t None if undefined)."""
    col = collision_setup(**kwargs)
    out = jax.jit(lambda p: measure(col, p))(col.params)
    res = {k: float(v) for k, v in out.items() if k != "separated"}
    res["separated"] = bool(out["separated"])
    for key in ("e_t", "vt_ratio", "spin_out"):
        if not math.isfinite(res[key]):
            res[key] = None
    if not res["separated"]:
        res["t_c"] = None
    res["dt"] = float(kwargs.get("dt", 1e-4))
    res["n_steps"] = col.n_steps
    return res
