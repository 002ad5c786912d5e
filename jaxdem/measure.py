"""Flow measurements: slab profiles, stresses, bulk series, steady state, flow regime
and the Bagnold fit.

Profiles bin grains by centre in slabs of width dz along z (from `z0`). Time averages
are ratios of summed extensive quantities (`slab_sums` adds up over samples,
`profiles` divides once), so a slab's mean velocity is mass-weighted over all samples.
Stress is compressive-positive:

    sigma_ab = [ sum_i m_i dv_a dv_b  +  sum_contacts r_ij,a F_ij,b ] / V_slab,

dv = v - <v>(z) (the slab's time-averaged mean), r_ij = x_i - x_j, F_ij the force on
i from j. The contact term is split among slabs by the branch vector: each slab gets
the fraction of the segment from x_j to x_i whose z lies in it (a horizontal branch
goes to the slab of its ends), so sigma_zz and sigma_xz = sum r_z F_x / V are the slab
averages of the z and x force per area crossing horizontal planes (grain-grain
contacts; wall contacts are boundary tractions and not included). The tensor is not
symmetrised: the contact stress of frictional grains is not symmetric while their spins
change, and the momentum balance across horizontal planes holds for sum r_z F_x, not
for the mean with sum r_x F_z (in a creeping tilted pile the two differed by 3%,
tests/test_chute.py::test_static_tilted_pile_force_balance). With
gravity (g sin theta, 0, -g cos theta) a steady flow then has sigma_zz = rho g cos
theta (h - z) and sigma_xz = -rho g sin theta (h - z): `stress_ratio` reports
-sigma_xz / sigma_zz, which is tan(theta) in steady flow.

Everything taking a `State` is jittable and differentiable in velocities, forces
and parameters (binning is piecewise constant in the positions).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .forces import kinematics, pair_contacts
from .params import Params
from .scene import Scene

def grain_volume(radius):
    return 4.0 / 3.0 * jnp.pi * radius ** 3


def contact_stress_terms(scene: Scene, params: Params, state):
    """Per-slot contact virial terms r_ij,a F_ij,b, (N, K, 3, 3) in mg d, at the state's
    positions and velocities (history as stored; nothing integrated)."""
    kin = kinematics(state.position, state.velocity, state.velocity, state.angular_velocity,
                     state.angular_velocity, state.radius, state.mass, state.frozen)
    p0 = params.replace(dt=jnp.zeros_like(params.dt))
    d, n, out = pair_contacts(scene, p0, kin, state.neighbor.idx, state.history)
    f = tuple(out.f_n * c for c in n)
    if out.f_t is not None:
        f = tuple(a + b for a, b in zip(f, out.f_t))
    return jnp.stack([jnp.stack([d[a] * f[b] for b in range(3)], -1) for a in range(3)], -2)


def contact_branch_z(scene: Scene, state):
    """z component of the branch vectors x_i - x_j over the neighbour list, (N, K), d."""
    idx = state.neighbor.idx
    dz = state.position[:, None, 2] - state.position[idx, 2]
    if scene.periodic[2]:
        dz = dz - scene.box[2] * jnp.round(dz / scene.box[2])
    return dz


def branch_fractions(z, branch_z, z0, dz, n_bins):
    """Fraction of each branch segment [z_i - branch_z, z_i] inside each slab, (N, K, B);
    a horizontal branch goes whole to the slab of its end point z_i."""
    top = z[:, None]
    bottom = top - branch_z
    lo, hi = jnp.minimum(top, bottom)[..., None], jnp.maximum(top, bottom)[..., None]
    edges = z0 + dz * jnp.arange(n_bins + 1)
    inside = jnp.clip(jnp.minimum(hi, edges[1:]) - jnp.maximum(lo, edges[:-1]), 0.0, None)
    length = hi - lo
    flat = length[..., 0] <= 1e-12 * dz
    safe = jnp.where(flat[..., None], 1.0, length)
    in_slab = (top[..., None] >= edges[:-1]) & (top[..., None] < edges[1:])
    return jnp.where(flat[..., None], in_slab.astype(z.dtype), inside / safe)


@functools.partial(jax.jit, static_argnames=("scene", "n_bins"))
def slab_sums(scene: Scene, params: Params, state, z0, dz, n_bins: int):
    """Extensive per-slab sums of one snapshot (add them over samples).

    Args:
      z0: bottom of the first slab (d); dz: slab width (d); n_bins: number of slabs.
    Returns:
      dict of (n_bins, ...) arrays over mobile grains: count, volume (grain volume, d^3),
      mass, momentum (3,), momentum2 (3, 3) (sum m v_a v_b), and over all contacts
      sigma_contact (3, 3) (sum of the half contact virials assigned to the slab).
    """
    z = state.position[:, 2]
    b = jnp.floor((z - z0) / dz).astype(jnp.int32)
    b = jnp.where((b >= 0) & (b < n_bins), b, n_bins)  # overflow bin, dropped
    mobile = ~state.frozen
    seg = lambda x: jax.ops.segment_sum(x, b, num_segments=n_bins + 1)[:n_bins]
    m = jnp.where(mobile, state.mass, 0.0)
    v = state.velocity
    sums = dict(count=seg(mobile.astype(v.dtype)), volume=seg(jnp.where(mobile, grain_volume(state.radius), 0.0)),
                mass=seg(m), momentum=seg(m[:, None] * v), momentum2=seg(m[:, None, None] * v[:, :, None] * v[:, None, :]))
    if state.neighbor is not None:
        w = contact_stress_terms(scene, params, state)
        frac = branch_fractions(z, contact_branch_z(scene, state), z0, dz, n_bins)
        # rows i and j both hold the pair: half each
        sums["sigma_contact"] = 0.5 * jnp.einsum("nkb,nkac->bac", frac, w)
    else:
        sums["sigma_contact"] = jnp.zeros((n_bins, 3, 3), v.dtype)
    return sums


def add_sums(a, b):
    """Sum of two `slab_sums` results (None is the empty sum)."""
    return b if a is None else jax.tree.map(jnp.add, a, b)


def profiles(sums, n_samples, z0, dz, area):
    """Time-averaged intensive profiles from summed `slab_sums` over `n_samples` snapshots.

    Args:
      area: Lx Ly (d^2), so a slab's volume is area dz.
    Returns dict (numpy, (n_bins,)): z (slab centres, d), phi (packing fraction), vx, vy,
      vz (mass-weighted mean, d/tau), temperature (<|dv|^2>/3, g d), sigma_xx, sigma_yy,
      sigma_zz (mg/d^2), sigma_xz (x force per area across horizontal planes, index order
      (plane normal z, force x) of the module docstring, mg/d^2), stress_ratio (-sigma_xz/sigma_zz),
      count (mean grains per slab).
    """
    s = jax.tree.map(np.asarray, sums)
    n_bins = s["mass"].shape[0]
    vol = area * dz * n_samples
    mass = s["mass"]
    has = mass > 0
    safe_m = np.where(has, mass, 1.0)
    v = np.where(has[:, None], s["momentum"] / safe_m[:, None], 0.0)
    kin = s["momentum2"] - s["momentum"][:, :, None] * v[:, None, :]  # sum m dv_a dv_b
    sigma = (kin + s["sigma_contact"]) / vol  # [slab, r component, F component]
    szz = sigma[:, 2, 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(szz > 0, -sigma[:, 2, 0] / np.where(szz > 0, szz, 1.0), np.nan)
    return dict(z=z0 + dz * (np.arange(n_bins) + 0.5), phi=s["volume"] / vol, vx=v[:, 0], vy=v[:, 1], vz=v[:, 2],
                temperature=np.where(has, np.trace(kin, axis1=1, axis2=2) / (3.0 * safe_m), 0.0),
                sigma_xx=sigma[:, 0, 0], sigma_yy=sigma[:, 1, 1], sigma_zz=szz, sigma_xz=sigma[:, 2, 0],
                stress_ratio=ratio, count=s["count"] / n_samples)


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
# two-sided 95% quantiles of Student's t, by degrees of freedom (the normal 1.96 beyond)
_T95 = (12.71, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131)


def t95(dof: int) -> float:
    """Two-sided 95% quantile of Student's t with `dof` degrees of freedom."""
    return _T95[dof - 1] if dof <= len(_T95) else 1.96


def linear_trend(t, x):
    """Least-squares slope of x(t) and its standard error from the residuals (n - 2
    degrees of freedom; n >= 3 points taken as independent)."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    if len(x) < 3:
        raise ValueError(f"linear_trend needs at least 3 points, got {len(x)}")
    tc = t - t.mean()
    sxx = float(np.dot(tc, tc))
    slope = float(np.dot(tc, x - x.mean())) / sxx
    resid = x - x.mean() - slope * tc
    return slope, float(np.sqrt(np.dot(resid, resid) / (len(x) - 2) / sxx))


def statistical_inefficiency(x):
    """Integrated autocorrelation time of a series in samples, g = 1 + 2 sum_k rho(k)
    over the initial positive autocorrelations (g = 1 for uncorrelated samples): n
    correlated samples carry the information of n / g independent ones."""
    r = np.asarray(x, float) - np.mean(x)
    var = float(np.dot(r, r))
    g = 1.0
    for k in range(1, len(r) // 2):
        rho = float(np.dot(r[:-k], r[k:])) / var if var > 0 else 0.0
        if rho <= 0:
            break
        g += 2.0 * rho
    return g


def relative_drift(t, x, duration):
    """The change of x over `duration` that its least-squares slope implies, relative to
    its mean, with the half-width of its 95% interval: the slope's standard error from
    the residuals times the square root of their `statistical_inefficiency` g (correlated
    samples), Student t at n/g - 2 degrees of freedom. Returns (drift, error, slope, its
    standard error)."""
    t, x = np.asarray(t, float), np.asarray(x, float)
    slope, se = linear_trend(t, x)
    g = statistical_inefficiency(x - x.mean() - slope * (t - t.mean()))
    se *= np.sqrt(g)
    mean = abs(float(x.mean()))
    return slope * duration / mean, t95(max(int(len(x) / g) - 2, 1)) * se * duration / mean, slope, se


def block_bounds(first, n_samples, n_blocks=STEADY_BLOCKS):
    """Sample indices (n_blocks' + 1,) splitting the averaging window [first, n_samples)
    into n_blocks' = min(n_blocks, n_samples - first) blocks of (nearly) equal length."""
    n = n_samples - first
    nb = min(n_blocks, n)
    return np.asarray([first + -(-(j * n) // nb) for j in range(nb + 1)]) if nb > 0 else np.asarray([first])


def mean_and_error(x):
    """Mean of block values and its standard error (blocks taken as independent)."""
    x = np.asarray(x, float)
    return float(x.mean()), float(x.std(ddof=1) / np.sqrt(len(x)))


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


def slab_mass_momentum(state, z0, dz, n_bins):
    """Mass and x momentum of the mobile grains in each slab of one snapshot (host
    numpy): (2, n_bins), or (members, 2, n_bins) for a batched state."""
    x, v = np.asarray(state.position), np.asarray(state.velocity)
    m = np.where(np.asarray(state.frozen), 0.0, np.asarray(state.mass))
    if x.ndim == 3:
        return np.stack([_slab_mass_momentum(x[b], v[b], m[b], z0, dz, n_bins) for b in range(x.shape[0])])
    return _slab_mass_momentum(x, v, m, z0, dz, n_bins)


def _slab_mass_momentum(x, v, m, z0, dz, n_bins):
    b = np.floor((x[:, 2] - z0) / dz).astype(int)
    keep = (b >= 0) & (b < n_bins)
    out = np.zeros((2, n_bins))
    np.add.at(out[0], b[keep], m[keep])
    np.add.at(out[1], b[keep], (m * v[:, 0])[keep])
    return out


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


def pile_extent(prof, frac=0.5):
    """The pile's top slab and free surface: walking up from the densest slab, the last
    slab with phi above `frac` x the maximum. Returns (slab index, surface z = its upper
    edge, d)."""
    phi = prof["phi"]
    top = int(np.argmax(phi))
    while top + 1 < len(phi) and phi[top + 1] > frac * phi.max():
        top += 1
    dz = prof["z"][1] - prof["z"][0]
    return top, float(prof["z"][top] + 0.5 * dz)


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


def bulk_slice(prof, z_base, h, margin=3.0):
    """Mask of slabs in the bulk: at least `margin` d from the base and the surface."""
    z = prof["z"] - z_base
    return (z > margin) & (z < h - margin)
