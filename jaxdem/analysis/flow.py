"""Flow measures of a chute run: bulk series, window means, the flow regime and the
steady-flow criterion (README, "Steady state"), the momentum balance's inertia term,
and the Bagnold profile fit."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .profiles import grain_volume
from .statistics import mean_and_error, relative_drift, t95


def bulk_series(state, area):
    """Scalars of one snapshot over mobile grains: mean_vx (d/tau), kinetic_energy
    (translational + rotational, per grain, mg d), flow_rate (volume flux through a
    plane x = const per unit width, sum_i V_i v_x,i / (Lx Ly), d^2/tau)."""
    mobile = ~state.frozen
    n = jnp.maximum(jnp.sum(mobile), 1)
    m = jnp.where(mobile, state.mass, 0.0)
    v = state.velocity
    ke = 0.5 * jnp.sum(m[:, None] * v * v)
    if state.angular_velocity is not None:
        inertia = 0.4 * m * state.radius ** 2
        ke = ke + 0.5 * jnp.sum(inertia[:, None] * state.angular_velocity ** 2)
    vol = jnp.where(mobile, grain_volume(state.radius), 0.0)
    return dict(mean_vx=jnp.sum(jnp.where(mobile, v[:, 0], 0.0)) / n, kinetic_energy=ke / n,
                flow_rate=jnp.sum(vol * v[:, 0]) / area)


def window_means(series, window):
    """Means of `series` over consecutive windows of `window` samples (the tail that
    does not fill a window is dropped)."""
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a whole number of samples >= 1, got {window}")
    x = np.asarray(series, dtype=float)
    n = len(x) // window
    return x[: n * window].reshape(n, window).mean(axis=1)


def steady_state(mean_vx, window, rtol=0.05, v_floor=1e-3):
    """Steady-state test on a mean-velocity series sampled at equal intervals.

    Criterion: the last three window means m_{k-2}, m_{k-1}, m_k satisfy
    |m_j - m_{j-1}| <= rtol max(|m_j|, v_floor) for both successive pairs.
    Returns (steady: bool, window means).
    """
    m = window_means(mean_vx, window)
    if len(m) < 3:
        return False, m
    change = np.abs(np.diff(m[-3:]))
    return bool(np.all(change <= rtol * np.maximum(np.abs(m[-2:]), v_floor))), m


def flow_regime(mean_vx, window, rtol=0.05, v_stop=1e-3, stop_drop=0.1):
    """What a mean-velocity series alone shows:
    "no_flow": the last window mean is below v_stop (d/tau), or below stop_drop x the
      largest window mean of the run (the pile flowed after tilting and came to rest:
      what is left is creep, which never quite reaches zero);
    "steady": `steady_state` holds (the last three window means agree within rtol);
    "accelerating": the window means rose by more than rtol over each of the last two windows;
    "transient": none of these yet (e.g. still decelerating, or fewer than 3 windows).
    Its "steady" is necessary, not sufficient: a start-up plateau passes it. What a
    chute run reports is `steady_flow`, which adds the flow's duration, the trend over
    the averaging window and the momentum balance."""
    steady, m = steady_state(mean_vx, window, rtol)
    if len(m) and (abs(m[-1]) < v_stop or abs(m[-1]) < stop_drop * np.max(np.abs(m))):
        return "no_flow"
    if steady:
        return "steady"
    if len(m) >= 3 and np.all(np.diff(m[-3:]) > rtol * np.abs(m[-2:])):
        return "accelerating"
    return "transient"


# The steady-flow criterion of `steady_flow` (README, "Steady state").
STEADY_FLOW_TIMES = 10.0   # the flow must have lasted this many flow times h/<v_x>
STEADY_BLOCKS = 10         # blocks of the averaging window: the trend and the errors come from them
STEADY_MIN_BLOCKS = 4      # fewer blocks (short runs) cannot show a trend or an error
STEADY_DRIFT = 0.10        # largest change of <v_x> over the averaging window its trend may imply (and the
                           # resolution its 95% interval must reach): the steady-flow test's tolerance
STEADY_BALANCE = 0.01      # accuracy of the stress ratio, fraction of tan(theta) (static pile, tests/test_chute.py)


def block_bounds(first, n_samples, n_blocks=STEADY_BLOCKS):
    """Sample indices (n_blocks' + 1,) splitting the averaging window [first, n_samples)
    into n_blocks' = min(n_blocks, n_samples - first) blocks of (nearly) equal length."""
    n = n_samples - first
    nb = min(n_blocks, n)
    return np.asarray([first + -(-(j * n) // nb) for j in range(nb + 1)]) if nb > 0 else np.asarray([first])


@dataclasses.dataclass(frozen=True)
class Regime:
    """A run's flow regime ("no_flow", "steady", "accelerating" or "transient") and the
    reason: the criterion that decided it, with its numbers."""

    regime: str
    reason: str


def steady_flow(time, mean_vx, first, *, h, theta, flow_time=0.0, ratio=None, ratio_blocks=None,
                inertia=None, inertia_blocks=None, window=None, dt=None) -> Regime:
    """The regime of a chute run, "steady" only on this evidence (checked in order):

    1. `flow_regime` of the mean-velocity series (windows of `window` samples) is not
       "no_flow" and not "accelerating" (those are reported as such).
    2. The averaging window (samples first..end) holds at least STEADY_MIN_BLOCKS blocks
       (`block_bounds`: up to STEADY_BLOCKS).
    3. Duration: the flow has lasted (flow_time before the run plus the run) at least
       STEADY_FLOW_TIMES flow times h / <v_x> (<v_x> the window's mean).
    4. No trend beyond the tolerance: the change of <v_x> over the averaging window that
       its least-squares slope implies (the drift) is at most STEADY_DRIFT of <v_x>, and
       resolved to better than that (95% interval; the slope's standard error from the
       residuals, scaled by the square root of their `statistical_inefficiency`: the
       samples of a flow are correlated; Student t at n / g - 2 degrees of freedom).
       Significance alone is not the test: a small pile's <v_x> wanders by several % on
       the window's time scale, so a resolved drift of a few % is common in flows that
       are steady within their fluctuations (README, "Steady state").
    5. Momentum balance of the grains above the bulk planes, -sigma_xz/sigma_zz =
       tan(theta) - I (I: their x-momentum change per time over their weight normal to
       the base, `inertia`): the residual over the window is within the 95% interval of
       its block values' mean, or within STEADY_BALANCE tan(theta) (the stress
       measurement's own accuracy); and I is zero within its 95% interval (the grains
       above the bulk do not accelerate).

    Args:
      time, mean_vx: the run's series (tau, d/tau), one row per sample.
      first: index of the averaging window's first sample.
      h: pile height (d); theta: tilt (degrees); flow_time: tau of flow before the run.
      ratio, inertia: window values; ratio_blocks, inertia_blocks: per block
        (None when not measured: then never "steady").
      dt: time step (tau), to state the steps a longer run needs.
    """
    time, v = np.asarray(time, float), np.asarray(mean_vx, float)
    window = window or max(len(v) // 5, 1)
    velocity_regime = flow_regime(v, window)
    m = window_means(v, window)
    if velocity_regime == "no_flow":
        return Regime("no_flow", f"last window <v_x> = {m[-1]:.3g} d/tau: below 1e-3 d/tau or a tenth of the "
                                 f"largest window mean {np.max(np.abs(m)):.3g}")
    if velocity_regime == "accelerating":
        return Regime("accelerating", "window means of <v_x> rose by more than 5% over each of the last two "
                                      "windows (" + ", ".join(f"{x:.3g}" for x in m[-3:]) + " d/tau)")
    bounds = block_bounds(first, len(v))
    n_blocks = len(bounds) - 1
    if n_blocks < STEADY_MIN_BLOCKS:
        return Regime("transient", f"{len(v) - first} samples in the averaging window: fewer than "
                                   f"{STEADY_MIN_BLOCKS} blocks to judge a trend (run longer or sample more often)")
    t0 = time[first - 1] if first > 0 else 0.0  # the window starts where sample first-1 ended
    t_window = time[-1] - t0
    vbar = float(np.mean(v[first:]))
    t_flow = flow_time + time[-1]
    need = STEADY_FLOW_TIMES * h / vbar if vbar > 0 else np.inf
    if not t_flow >= need:
        steps = f" ({int(np.ceil((need - flow_time) / dt)):,} steps at dt = {dt:g})" if dt and np.isfinite(need) else ""
        return Regime("transient", f"flowed {t_flow:.3g} tau, {t_flow / need if np.isfinite(need) else 0:.2g} of the "
                                   f"{STEADY_FLOW_TIMES:g} flow times h/<v_x> = {need:.3g} tau (h = {h:.3g} d, "
                                   f"<v_x> = {vbar:.3g} d/tau) a steady flow needs: run at least "
                                   f"{need - flow_time:.3g} tau{steps}")
    drift, drift_error, slope, se = relative_drift(time[first:], v[first:], t_window)
    trend = (f"<v_x> drift {100 * drift:+.2g}% +- {100 * drift_error:.2g}% (95%) over the last {t_window:.3g} tau "
             f"(slope {slope:.3g} /tau, standard error {se:.2g})")
    if abs(drift) > STEADY_DRIFT:
        return Regime("transient", f"{trend}: more than {100 * STEADY_DRIFT:g}%")
    if drift_error > STEADY_DRIFT:
        return Regime("transient", f"{trend}: too noisy to resolve a {100 * STEADY_DRIFT:g}% drift (average longer)")
    if ratio is None or ratio_blocks is None or not np.isfinite(ratio) or not np.all(np.isfinite(ratio_blocks)):
        return Regime("transient", f"{trend}, but the momentum balance was not measured (no bulk slabs 3 d from "
                                   "base and surface, or no block stresses)")
    tan = np.tan(np.deg2rad(theta))
    residual = ratio - (tan - inertia)
    _, residual_se = mean_and_error(np.asarray(ratio_blocks) - (tan - np.asarray(inertia_blocks)))
    _, inertia_se = mean_and_error(inertia_blocks)
    balance = (f"-sigma_xz/sigma_zz = {ratio:.4g}, tan(theta) - I = {tan - inertia:.4g} "
               f"(I = {inertia:.2g} +- {inertia_se:.2g})")
    if abs(residual) > max(t95(n_blocks - 1) * residual_se, STEADY_BALANCE * tan):
        return Regime("transient", f"{trend}; momentum balance off: {balance}, residual {residual:.2g} "
                                   f"+- {residual_se:.2g}")
    if abs(inertia) > t95(n_blocks - 1) * inertia_se:
        return Regime("transient", f"{trend}; {balance}: the grains above the bulk still "
                                   f"{'accelerate' if inertia > 0 else 'decelerate'}")
    return Regime("steady", f"flowed {t_flow:.3g} tau = {t_flow * vbar / h:.3g} flow times h/<v_x>; {trend}; "
                            f"{balance}")


def inertia_above(edges, times, planes, theta, g=1.0):
    """The inertia term I of the momentum balance of the grains above the planes: the
    change of their x momentum from the first to the last snapshot over the elapsed
    time and their weight normal to the base, summed over the planes:
    I = sum_planes dP_x / (T g cos(theta) sum_planes M) (M: mean of the two snapshots).

    Args:
      edges: (2, 2, n_bins) `slab_mass_momentum` at the start and the end.
      times: (2,) their times (tau).  planes: (n_bins,) bool, the slabs whose lower
        edges are the planes.
    """
    above = np.cumsum(np.asarray(edges)[..., ::-1], axis=-1)[..., ::-1]  # sum over the slabs above each lower edge
    mass = 0.5 * (above[0, 0] + above[1, 0])[planes].sum()
    d_p = (above[1, 1] - above[0, 1])[planes].sum()
    return float(d_p / ((times[1] - times[0]) * g * np.cos(np.deg2rad(theta)) * mass))


def bagnold_fit(z, vx, h, z_base=0.0):
    """Least-squares fit v_x(z) = A [h^(3/2) - (h - z)^(3/2)], z from the base surface.

    Args:
      z, vx: slab centres (d) and mean velocities (d/tau) inside the pile.
      h: pile height above the base (d).
    Returns (A in 1/(tau d^(1/2)), R^2 of the fit).
    """
    zz = np.asarray(z, float) - z_base
    v = np.asarray(vx, float)
    keep = (zz > 0) & (zz < h)
    f = h ** 1.5 - (h - zz[keep]) ** 1.5
    v = v[keep]
    if len(v) < 2 or not np.any(f > 0):
        raise ValueError(f"bagnold_fit needs at least 2 slabs with 0 < z < h = {h}, got {len(v)}")
    a = float(np.dot(f, v) / np.dot(f, f))
    ss_res = float(np.sum((v - a * f) ** 2))
    ss_tot = float(np.sum((v - v.mean()) ** 2))
    return a, (1.0 - ss_res / ss_tot if ss_tot > 0 else 0.0)
