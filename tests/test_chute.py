"""Chute scene, measurements, sweeps and the chute CLI.

The physics checks run a small but honest chute (5.25 x 5.25 d, h = 8, rough base of
frozen grains, reference grain): built once per module.
"""
import dataclasses
import json
import os
import subprocess
import warnings
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxdem.scenes import chute as CH

from jaxdem.app import chute_run as CR
from jaxdem import analysis as M
from jaxdem import Scene, init_state, make_params
from jaxdem.engine.forces import kinematics, pair_contacts

SMALL = CH.ChuteConfig(theta=24.0, height=8.0, lx=5.25, ly=5.25, seed=3)


@pytest.fixture(scope="module")
def chute():
    return CH.build(SMALL, settle_steps=200_000)


def _pile(n=40, seed=0):
    """A loose random frictional configuration with some contacts (no dynamics)."""
    rng = np.random.default_rng(seed)
    scene = Scene(box=(5.0, 5.0, 8.0), boundary="periodic_xy", neighbor_method="cell")
    params = make_params(scene)
    x = []
    while len(x) < n:
        p = rng.uniform([0, 0, 0.5], [5, 5, 6.0])
        d = np.asarray(x) - p if x else np.zeros((0, 3))
        d[:, :2] -= 5.0 * np.round(d[:, :2] / 5.0)
        if not x or np.min(np.linalg.norm(d, axis=1)) > 0.99:
            x.append(p)
    x = np.asarray(x)
    v = rng.normal(size=(n, 3))
    state = init_state(scene, params, x, 0.5, velocity=v, angular_velocity=rng.normal(size=(n, 3)),
                       frozen=np.arange(n) < 4)
    return scene, params, state


def test_slab_sums_match_direct_computation():
    """Binning, mass-weighted means, kinetic and contact stress (branch-vector split)
    against a per-grain / per-pair numpy loop (forces from the pair kernel)."""
    scene, params, state = _pile()
    z0, dz, nb = 0.0, 1.5, 5
    sums = M.slab_sums(scene, params, state, z0, dz, nb)
    prof = M.profiles(sums, 1, z0, dz, 25.0)
    x, v = np.asarray(state.position), np.asarray(state.velocity)
    m, r, fr = np.asarray(state.mass), np.asarray(state.radius), np.asarray(state.frozen)
    b = np.floor((x[:, 2] - z0) / dz).astype(int)
    vol = 25.0 * dz
    # the force on i from j, from the kernel; the branch vector recomputed here
    kin = kinematics(state.position, state.velocity, state.velocity, state.angular_velocity,
                     state.angular_velocity, state.radius, state.mass, state.frozen)
    d, n, out = pair_contacts(scene, params.replace(dt=jnp.zeros(())), kin, state.neighbor.idx, state.history)
    idx = np.asarray(state.neighbor.idx)
    f = np.stack([np.asarray(out.f_n) * np.asarray(c) for c in n], -1) + np.stack([np.asarray(c) for c in out.f_t], -1)
    sigma_c = np.zeros((nb, 3, 3))
    n_contacts = 0
    for i in range(len(x)):
        for k, j in enumerate(idx[i]):
            if j >= len(x) or j < i or not np.any(f[i, k]):
                continue  # each pair once
            rij = x[i] - x[j]
            rij[:2] -= 5.0 * np.round(rij[:2] / 5.0)
            assert np.linalg.norm(rij) < r[i] + r[j]  # only touching pairs carry force
            n_contacts += 1
            lo, hi = sorted((x[i, 2] - rij[2], x[i, 2]))  # the branch segment's z range
            for g in range(nb):
                a, c = z0 + g * dz, z0 + (g + 1) * dz
                sigma_c[g] += max(0.0, min(hi, c) - max(lo, a)) / (hi - lo) * np.outer(rij, f[i, k])
    assert n_contacts > 0
    for g in range(nb):
        sel = (b == g) & ~fr
        if not sel.any():
            continue
        mass = m[sel].sum()
        vbar = (m[sel, None] * v[sel]).sum(0) / mass
        dv = v[sel] - vbar
        kin_s = (m[sel, None, None] * dv[:, :, None] * dv[:, None, :]).sum(0)
        sig = (kin_s + sigma_c[g]) / vol  # [r component, F component]
        np.testing.assert_allclose(prof["vx"][g], vbar[0], rtol=1e-12)
        np.testing.assert_allclose(prof["phi"][g], (np.pi / 6 * (2 * r[sel]) ** 3).sum() / vol, rtol=1e-12)
        np.testing.assert_allclose(prof["temperature"][g], np.sum(m[sel] * (dv ** 2).sum(1)) / (3 * mass), rtol=1e-10)
        np.testing.assert_allclose(prof["sigma_zz"][g], sig[2, 2], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(prof["sigma_xz"][g], sig[2, 0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(prof["sigma_xx"][g], sig[0, 0], rtol=1e-10, atol=1e-12)


def test_contact_stress_gradient_matches_finite_differences():
    """d(total contact sigma_zz)/d(k_n, gamma_n) from jax.grad vs central differences."""
    scene, params, state = _pile()

    def szz(k_n, gamma_n):
        p = params.replace(normal=params.normal.__class__(k_n, gamma_n))
        return jnp.sum(M.slab_sums(scene, p, state, 0.0, 1.5, 5)["sigma_contact"][:, 2, 2])

    k, g = params.normal.k_n, params.normal.gamma_n
    grad = jax.grad(szz, argnums=(0, 1))(k, g)
    for i, (h, a) in enumerate(((1e-2 * k, (k, g)), (1e-3 * g, (k, g)))):
        plus, minus = list(a), list(a)
        plus[i], minus[i] = a[i] + h, a[i] - h
        fd = (szz(*plus) - szz(*minus)) / (2 * h)
        np.testing.assert_allclose(grad[i], fd, rtol=1e-6)  # linear in both: FD exact to round-off
        assert abs(float(grad[i])) > 0


def test_bagnold_fit_recovers_the_profile():
    """A and R^2 = 1 for an exact Bagnold profile; a linear profile fits worse."""
    h, a = 17.0, 0.037
    z = np.arange(0.5, 17.0, 1.0)
    fit_a, r2 = M.bagnold_fit(z, a * (h ** 1.5 - (h - z) ** 1.5), h)
    np.testing.assert_allclose(fit_a, a, rtol=1e-12)
    np.testing.assert_allclose(r2, 1.0, atol=1e-12)
    _, r2_lin = M.bagnold_fit(z, 0.1 * z, h)
    assert r2_lin < 0.99
    with pytest.raises(ValueError, match="h = 3"):
        M.bagnold_fit(np.array([5.0, 6.0]), np.array([1.0, 2.0]), 3.0)


def test_flow_regime_classification():
    """The stated criteria on constructed series."""
    t = np.arange(300)
    assert M.flow_regime(np.full(300, 0.8) + 1e-4 * np.sin(t), 30) == "steady"
    assert M.flow_regime(0.1 + 0.01 * t, 30) == "accelerating"
    assert M.flow_regime(np.exp(-t / 20.0), 30) == "no_flow"
    assert M.flow_regime(1.0 - 0.002 * t, 30) == "transient"
    assert M.flow_regime(np.ones(40), 30) == "transient"  # one window: undecided
    # flowed at 0.2 d/tau after tilting, then came to rest: creep at 5e-3 (above v_stop) is no flow
    creep = np.where(t < 100, 0.2, 5e-3) + 1e-4 * np.sin(t)
    assert M.flow_regime(creep, 30) == "no_flow"
    assert M.flow_regime(creep, 30, stop_drop=0.01) == "steady"  # the drop criterion alone decides it
    assert M.flow_regime(np.full(300, 5e-3) + 1e-5 * np.sin(t), 30) == "steady"  # slow but never faster
    for window in (0, -3, 2.5):
        with pytest.raises(ValueError, match="window"):
            M.flow_regime(creep, window)


TAN24 = float(np.tan(np.deg2rad(24.0)))


def _steady_flow(v, tau=200.0, h=10.0, flow_time=0.0, ratio=TAN24, inertia=0.0, scatter=0.002, seed=1):
    """`analysis.steady_flow` of a constructed series v over `tau`, averaged over its last
    half, with block stress ratios and inertia terms scattered by `scatter` about the
    given window values."""
    v = np.asarray(v, float)
    t = tau * np.arange(1, len(v) + 1) / len(v)
    rng = np.random.default_rng(seed)
    ratio_b, inertia_b = ratio + scatter * rng.normal(size=10), inertia + scatter * rng.normal(size=10)
    return M.steady_flow(t, v, len(v) // 2, h=h, theta=24.0, flow_time=flow_time, ratio=ratio, ratio_blocks=ratio_b,
                         inertia=inertia, inertia_blocks=inertia_b, dt=1e-4)


def test_steady_flow_criterion_on_constructed_series():
    """`analysis.steady_flow` calls a flow steady only on its stated evidence; each
    series below fails one of its criteria (the reason says which)."""
    rng = np.random.default_rng(0)
    t = np.linspace(0.1, 200.0, 2000)
    noise = 0.02 * rng.normal(size=t.size)
    steady = _steady_flow(1.2 + noise)  # noise around a constant: 200 tau = 24 flow times h/<v_x>
    assert steady.regime == "steady", steady.reason
    # slow monotone growth: +11% over the averaging window (the last 100 tau), while
    # successive 40 tau windows differ by 4.6%, within the 5% rule the chute reported before
    growth = 1.2 + 0.0016 * t + 0.005 * rng.normal(size=t.size)
    assert M.flow_regime(growth, 400) == "steady"
    verdict = _steady_flow(growth)
    assert verdict.regime == "transient" and "more than 10%" in verdict.reason, verdict.reason
    assert _steady_flow(1.2 + 0.0008 * t + 0.005 * rng.normal(size=t.size)).regime == "steady"  # +5.7%: within 10%
    # a plateau (after a start-up), then a rise: at 60 tau the run has seen only the
    # plateau, which is too short a flow; at 200 tau the rise shows
    rise = np.minimum(1.1, 0.04 * t) + 0.004 * np.clip(t - 140.0, 0.0, None) + 0.005 * rng.normal(size=t.size)
    early = _steady_flow(rise[:600], tau=60.0)
    assert M.flow_regime(rise[:600], 120) == "steady"
    assert early.regime == "transient" and "flow times" in early.reason, early.reason
    late = _steady_flow(rise)
    assert late.regime == "transient" and "more than 10%" in late.reason, late.reason
    # the start-up plateau of the old quickstart: 5 tau at 0.23 d/tau in a 10 d pile
    short = _steady_flow(0.23 + 0.002 * rng.normal(size=50), tau=5.0)
    assert short.regime == "transient" and "flow times" in short.reason and "steps" in short.reason, short.reason
    assert _steady_flow(1.2 + noise, tau=5.0, flow_time=195.0).regime == "steady"  # the flow before the run counts
    # so noisy that a 10% drift would not show (correlated noise: a random walk)
    walk = 1.2 + np.cumsum(0.01 * rng.normal(size=t.size))
    verdict = _steady_flow(walk)
    assert verdict.regime == "transient" and "too noisy" in verdict.reason, verdict.reason
    # momentum balance: a stress ratio 5% below tan(theta) with no inertia to explain it
    off = _steady_flow(1.2 + noise, ratio=0.95 * TAN24)
    assert off.regime == "transient" and "balance off" in off.reason, off.reason
    # the balance holds, with an inertia term of 2% of tan(theta): the grains above still accelerate
    acc = _steady_flow(1.2 + noise, ratio=0.98 * TAN24, inertia=0.02 * TAN24)
    assert acc.regime == "transient" and "accelerate" in acc.reason, acc.reason
    unmeasured = M.steady_flow(t, 1.2 + noise, 1000, h=10.0, theta=24.0)  # no stresses: no verdict
    assert unmeasured.regime == "transient" and "not measured" in unmeasured.reason
    few = M.steady_flow(t[:6], 1.2 + noise[:6], 3, h=10.0, theta=24.0, flow_time=500.0)
    assert few.regime == "transient" and "blocks" in few.reason


def test_trend_blocks_and_inertia_helpers():
    """linear_trend against numpy's fit and covariance; statistical_inefficiency of white
    noise (1) and of an AR(1) series ((1 + a)/(1 - a)); block_bounds splits the window
    evenly; inertia_above against a hand count of two slabs."""
    rng = np.random.default_rng(2)
    x = np.linspace(0.0, 10.0, 12)
    y = 0.3 * x + rng.normal(size=12)
    p, cov = np.polyfit(x, y, 1, cov=True)
    np.testing.assert_allclose(M.linear_trend(x, y), (p[0], np.sqrt(cov[0, 0])), rtol=1e-10)
    assert M.linear_trend(x, 2.0 - 0.5 * x) == pytest.approx((-0.5, 0.0), abs=1e-12)
    assert M.statistical_inefficiency(rng.normal(size=20_000)) == pytest.approx(1.0, abs=0.05)
    ar = np.zeros(200_000)
    kicks = rng.normal(size=ar.size)
    for i in range(1, ar.size):
        ar[i] = 0.8 * ar[i - 1] + kicks[i]
    assert M.statistical_inefficiency(ar) == pytest.approx(9.0, rel=0.05)  # (1 + 0.8) / (1 - 0.8)
    b = M.block_bounds(7, 40)
    assert b[0] == 7 and b[-1] == 40 and len(b) == M.STEADY_BLOCKS + 1 and set(np.diff(b)) == {3, 4}
    assert list(M.block_bounds(2, 5)) == [2, 3, 4, 5]  # fewer samples than blocks: one sample each
    # slabs (mass, x momentum): grains above the lower edges of slabs 1 and 2 gain 0.3 and 0.1 in 2 tau
    start = np.array([[1.0, 2.0, 1.0], [0.5, 1.0, 0.2]])
    end = np.array([[1.0, 2.0, 1.0], [0.5, 1.2, 0.3]])
    planes = np.array([False, True, True])
    mass_above = (2.0 + 1.0) + 1.0
    expected = (0.3 + 0.1) / (2.0 * np.cos(np.deg2rad(24.0)) * mass_above)
    np.testing.assert_allclose(M.inertia_above(np.stack([start, end]), np.array([3.0, 5.0]), planes, 24.0), expected)


def test_correlated_mean_error_matches_the_spread_of_means():
    """correlated_mean_error over 400 AR(1) series (a = 0.6, g = 4, 200 samples each): the
    median estimate within 15% of the standard deviation of the 400 means (itself known to
    ~4%), and about 95% of the means within 2 estimated errors of 0; NaN below
    MIN_ERROR_SAMPLES samples."""
    rng = np.random.default_rng(5)
    a, n, m = 0.6, 200, 400
    x = np.zeros((m, n + 100))
    kicks = rng.normal(size=x.shape)
    for i in range(1, x.shape[1]):
        x[:, i] = a * x[:, i - 1] + kicks[:, i]
    x = x[:, 100:]  # stationary
    means = x.mean(axis=1)
    errors = np.array([M.correlated_mean_error(row) for row in x])
    spread = means.std(ddof=1)
    assert np.median(errors) == pytest.approx(spread, rel=0.15)
    assert 0.90 <= np.mean(np.abs(means) < 2 * errors) <= 0.99
    assert np.isnan(M.correlated_mean_error(x[0, :M.MIN_ERROR_SAMPLES - 1]))
    assert np.isfinite(M.correlated_mean_error(x[0, :M.MIN_ERROR_SAMPLES]))


@pytest.mark.slow
def test_short_real_run_is_not_called_steady(chute):
    """5 tau of flow after tilting the settled test pile to 24 deg: a steady flow of this
    8 d pile needs hundreds of tau, so the run is not called steady, and the label says
    why. The trajectory is chaotic: on the one this test was written on, the last three
    window means agreed within 15% (a start-up plateau), and the verdict was transient by
    the flow-time rule, with how long to run; on today's (since the neighbour list's
    slot count is rounded up, its rows sum in another order; so did a flat pair kernel
    tried the same day) they still rise by more than 5% per window, and the verdict is
    accelerating. Each branch is checked against the series; the plateau case is pinned
    by test_steady_flow_criterion_on_constructed_series."""
    res = CR.run_chute(chute, 50_000, sample_every=1000)
    v = res["series"]["mean_vx"]
    assert res["flow_time"] == pytest.approx(5.0) and v[-1] > 0.1  # it flowed, for 5 tau
    means = M.window_means(v, len(v) // 5)
    if np.all(np.diff(means[-3:]) > 0.05 * np.abs(means[-2:])):
        assert res["regime"] == "accelerating" and "rose by more than 5%" in res["regime_reason"], res["regime_reason"]
    else:
        assert res["regime"] == "transient" and "flow times h/<v_x>" in res["regime_reason"], res["regime_reason"]
        assert "run at least" in res["regime_reason"]
    w = res["window"]  # mean_vx_sem: the error of the last window's mean, over its samples
    last = v[(len(v) // w - 1) * w:(len(v) // w) * w]
    assert res["mean_vx"] == pytest.approx(last.mean(), rel=1e-6)
    assert res["mean_vx_sem"] == pytest.approx(M.correlated_mean_error(last), rel=1e-12)


def test_chute_config_errors():
    for kw, match in ((dict(theta=95.0), "theta"), (dict(height=0.0), "height"), (dict(lx=2.0), "lx"),
                      (dict(base="bumpy"), "base"), (dict(polydispersity=0.6), "polydispersity"),
                      (dict(base_seed=-1), "base_seed"), (dict(base_seed=1.5), "base_seed")):
        with pytest.raises(ValueError, match=match):
            CH.ChuteConfig(**kw)


def test_base_seed_fixes_the_base_and_not_the_fill():
    """Piles of two seeds with one base_seed share every base grain and differ in the fill;
    without base_seed the base is the seed's own (base_seed = seed gives the same pile)."""
    def pile(**kw):
        config = CH.ChuteConfig(lx=4.0, ly=4.0, height=2.0, polydispersity=0.1, **kw)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # not settled: no settling steps
            c = CH.build(config, settle_steps=0)
        frozen = np.asarray(c.state.frozen)
        return np.asarray(c.state.position)[frozen], np.asarray(c.state.position)[~frozen], \
            np.asarray(c.state.radius)[~frozen]
    base_a, fill_a, r_a = pile(seed=1, base_seed=7)
    base_b, fill_b, r_b = pile(seed=2, base_seed=7)
    base_own, fill_own, _ = pile(seed=7)
    base_same, fill_same, _ = pile(seed=7, base_seed=7)
    np.testing.assert_array_equal(base_a, base_b)
    np.testing.assert_array_equal(base_a, base_own)
    assert np.abs(fill_a - fill_b).max() > 0.1 and np.abs(r_a - r_b).max() > 0.01
    np.testing.assert_array_equal(fill_own, fill_same)
    np.testing.assert_array_equal(base_own, base_same)
    base_1, _, _ = pile(seed=1)
    assert base_1.shape == base_a.shape and np.abs(base_1 - base_a).max() > 0.1


@pytest.mark.slow
def test_built_chute(chute):
    """Settled pile over a frozen base: N from h, nothing below the base, all at rest,
    gravity tilted to (sin theta, 0, -cos theta)."""
    s = chute.state
    fr = np.asarray(s.frozen)
    x = np.asarray(s.position)
    n_expected = SMALL.height * SMALL.lx * SMALL.ly * CH.PHI_NOMINAL / (np.pi / 6)
    assert abs((~fr).sum() - n_expected) <= 1
    assert fr.sum() > 0.8 * SMALL.lx * SMALL.ly  # base covers the floor (~1.1 grains per d^2 expected)
    assert x[~fr, 2].min() > x[fr, 2].min()
    v = np.asarray(s.velocity)[~fr]
    assert 0.5 * np.mean(np.sum(v * v, 1)) < 1e-3  # settled (before tilting)
    th = np.deg2rad(SMALL.theta)
    np.testing.assert_allclose(np.asarray(chute.params.gravity), [np.sin(th), 0, -np.cos(th)], rtol=1e-12)
    # settled pile height ~ h (PHI_NOMINAL sets N; the true packing differs by a few %)
    top = np.sort(x[~fr, 2])[-int(0.1 * SMALL.lx * SMALL.ly)]
    assert 0.75 * SMALL.height < top < 1.25 * SMALL.height


def test_another_run_of_the_chute_reuses_its_compiled_chunk(chute):
    """Run again, at another tilt or with another material, a chute traces and compiles
    no new chunk (its observation is one object per scene and slabs, reading each run's
    params), and the rerun's numbers are the first run's; the other material's contact
    stress is computed with that material (one profile sample: the final state's slab
    sums with the softer params, not with the first run's)."""
    from jaxdem.engine import rollout
    compiled = rollout._CHUNK_JIT[chute.scene.friction]
    first = CR.run_chute(chute, 1000, sample_every=500)
    size = compiled._cache_size()
    again = CR.run_chute(chute, 1000, sample_every=500)
    CR.run_chute(CH.tilt(chute, 20.0), 1000, sample_every=500)
    assert compiled._cache_size() == size
    np.testing.assert_array_equal(np.asarray(again["state"].position), np.asarray(first["state"].position))
    for key in ("mean_vx", "kinetic_energy"):
        np.testing.assert_array_equal(again["series"][key], first["series"][key])
    np.testing.assert_array_equal(again["stress_ratio"], first["stress_ratio"])
    softer = dataclasses.replace(chute, params=chute.params.replace(
        normal=dataclasses.replace(chute.params.normal, k_n=0.5 * chute.params.normal.k_n)))
    CR.run_chute(softer, 1000, sample_every=500)
    assert compiled._cache_size() == size
    # one profile sample per run (a chunk of another shape: compiled once for both materials)
    one = lambda c: CR.run_chute(c, 500, sample_every=500, profile_every=500, average_last=1.0)
    soft, stiff = one(softer), one(chute)
    assert compiled._cache_size() == size + 1
    n_bins, area = len(soft["profiles"]["z"]), SMALL.lx * SMALL.ly

    def direct(params, res):
        sums = M.slab_sums(chute.scene, params, res["state"], chute.z_base, 1.0, n_bins)
        return M.profiles(sums, 1, chute.z_base, 1.0, area)["sigma_zz"]
    for res, c in ((soft, softer), (stiff, chute)):
        np.testing.assert_allclose(res["profiles"]["sigma_zz"], direct(c.params, res), rtol=1e-12, atol=1e-12)
    assert not np.allclose(soft["profiles"]["sigma_zz"], direct(chute.params, soft), rtol=1e-3)


@pytest.mark.slow
def test_ensemble_over_tilt_equals_sequential(chute):
    """A vmap sweep over theta in one call follows each member's own trajectory."""
    thetas = [20.0, 26.0]
    res = CR.run_chute(chute, 2000, sample_every=500, thetas=thetas)
    for b, th in enumerate(thetas):
        single = CR.run_chute(CH.tilt(chute, th), 2000, sample_every=500)
        np.testing.assert_allclose(np.asarray(res["state"].position[b]), np.asarray(single["state"].position),
                                   rtol=0, atol=1e-9)
        np.testing.assert_allclose(res["series"]["mean_vx"][:, b], single["series"]["mean_vx"], rtol=1e-9, atol=1e-12)
    assert res["series"]["mean_vx"][-1, 1] > res["series"]["mean_vx"][-1, 0]  # steeper flows faster


@pytest.mark.slow
def test_static_tilted_pile_force_balance(chute):
    """Below theta_r the pile only creeps. Momentum balance at every sample: the force
    per area across a plane z equals the weight of the grains above plus their net
    force (m a; zero at rest). Checked: sigma_zz and -sigma_xz = their slab averages
    (time-averaged over the same samples), and -sigma_xz / sigma_zz = tan(theta) in the
    bulk (tolerances next to the asserts). The x balance holds for the unsymmetrised
    sigma_xz only: with the symmetrised one it was 1.5-1.7% off in a pile that crept
    (measured, throwaway script)."""
    from jaxdem import run
    theta, dz = 12.0, 1.0
    c = CH.tilt(chute, theta)
    # let the creep after tilting die down, until the pile is at rest: net force per grain
    # (rms, mg) << its weight and the fastest grain below 1e-3 d/tau, at four checks in a
    # row 5,000 steps apart. The creep is intermittent, so one quiet check is no evidence:
    # on one trajectory (an AVX-512 host, 2026-12-24) bursts (fastest grain 0.05-0.15 d/tau)
    # came every 15,000-30,000 steps until 165,000 steps, with lulls between them where the
    # net force fell to 0.008-0.014 mg (a single check, the criterion before, stopped at such
    # a lull at 40,000 steps and the next burst came during the samples below); from 170,000
    # steps on the fastest grain stayed below 3e-4 d/tau. On others, 120,000 steps left
    # 0.004 and 0.048 mg.
    mobile = ~np.asarray(c.state.frozen)
    net = lambda s: float(np.sqrt(np.mean(np.asarray(s.force)[mobile] ** 2)))
    fastest = lambda s: float(np.abs(np.asarray(s.velocity)[mobile]).max())
    state, relaxed, quiet = c.state, 0, 0
    while quiet < 4 and relaxed < 400_000:
        state, _, _ = run(c.scene, c.params, state, 5_000, chunk=5_000)
        relaxed += 5_000
        quiet = quiet + 1 if net(state) < 0.02 and fastest(state) < 1e-3 else 0
    assert quiet == 4, (net(state), fastest(state), relaxed)  # at rest before the balances are checked
    n_bins = int(np.ceil(c.scene.box[2] / dz)) + 2
    sums, weight, weight_x, area = None, 0.0, 0.0, SMALL.lx * SMALL.ly
    zc = dz * (np.arange(n_bins) + 0.5)
    m = np.asarray(state.mass)[mobile]
    for _ in range(10):
        state, _, _ = run(c.scene, c.params, state, 1000, chunk=1000)
        v = np.asarray(state.velocity)[mobile]
        assert 0.5 * np.mean(np.sum(v * v, 1)) < 1e-3  # quasi-static: accelerations << g
        sums = M.add_sums(sums, M.slab_sums(c.scene, c.params, state, 0.0, dz, n_bins))
        z = np.asarray(state.position)[mobile, 2]
        # each grain pushes on the part of the slab below its centre with its weight
        # m g cos(theta) plus its net force (contacts + gravity) along z
        push = m * np.cos(np.deg2rad(theta)) + np.asarray(state.force)[mobile, 2]
        push_x = m * np.sin(np.deg2rad(theta)) - np.asarray(state.force)[mobile, 0]
        below = np.clip((z[None, :] - (zc[:, None] - dz / 2)) / dz, 0.0, 1.0)
        weight, weight_x = weight + below @ push, weight_x + below @ push_x
    prof = M.profiles(sums, 10, 0.0, dz, area)
    weight, weight_x = weight / 10 / area, weight_x / 10 / area
    _, surface = M.pile_extent(prof)
    bulk = M.bulk_slice(prof, 0.0, surface, margin=2.0)
    assert bulk.sum() >= 3
    ratio = -np.sum(prof["sigma_xz"][bulk]) / np.sum(prof["sigma_zz"][bulk])
    assert net(state) < 0.02, net(state)  # still at rest after the samples
    np.testing.assert_allclose(ratio, np.tan(np.deg2rad(theta)), rtol=0.01)  # static: exact balance
    np.testing.assert_allclose(prof["sigma_zz"][bulk], weight[bulk], rtol=0.01)
    np.testing.assert_allclose(-prof["sigma_xz"][bulk], weight_x[bulk], rtol=0.01)


TINY = ["--lx", "4", "--ly", "4", "--height", "3", "--settle-steps", "4000", "--steps", "3000",
        "--sample-every", "500", "--quiet", "--json"]


def _cli_json(capsys, argv):
    from jaxdem.app.cli import main
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.mark.slow
def test_cli_chute_json_file_and_plot(tmp_path, capsys):
    """`jaxdem chute --json` keys, the HDF5 file's content, and `jaxdem plot`."""
    from jaxdem import io
    out = _cli_json(capsys, ["chute", *TINY, "--float64", "--plot", "--snapshot-every", "1500",
                             "--out", str(tmp_path / "run.h5")])
    for key in ("mean_vx", "regime", "phi_bulk", "bagnold_A", "stress_ratio", "particle_steps_per_s", "z", "vx", "phi"):
        assert key in out
    assert len(out["z"]) == len(out["vx"]) == len(out["phi"])
    run = io.read_run(tmp_path / "run.h5")
    assert len(run["series"]["mean_vx"]) == 6  # one sample per chunk
    window = max(6 // 5, 1)  # default: a fifth of the samples
    np.testing.assert_allclose(run["series"]["mean_vx"][-window:].mean(), out["mean_vx"], rtol=1e-12)
    assert sorted(run["snapshots"]) == [1500, 3000]
    assert run["summary"]["regime"] == out["regime"] and run["units"]["series/mean_vx"] == "d/tau"
    for png in out["figures"]:
        assert os.path.getsize(png) > 1000
    assert _cli_json(capsys, ["plot", str(tmp_path / "run.h5"), "--json"])["figures"] == out["figures"]


@pytest.mark.slow
@pytest.mark.parametrize("job", [["chute"], ["sweep", "--theta", "20,26", "--seeds", "0,1"]], ids=["chute", "sweep"])
def test_cli_resume_is_bit_exact(tmp_path, capsys, monkeypatch, job):
    """A run (single chute, or a 2-seed x 2-theta sweep) interrupted after 3 of 6 chunks
    (Ctrl-C: exit 130 and one line naming the --resume command, no traceback) and resumed
    from its file ends with the same state, series and summary as the uninterrupted run."""
    import h5py
    from jaxdem import io
    full = _cli_json(capsys, [*job, *TINY, "--float64", "--out", str(tmp_path / "full.h5")])
    calls = {"n": 0}
    original = io.RunFile.append_series

    def interrupt(self, data, units=None):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return original(self, data, units)

    monkeypatch.setattr(io.RunFile, "append_series", interrupt)
    from jaxdem.app.cli import main
    assert main([*job, *TINY, "--float64", "--out", str(tmp_path / "cut.h5")]) == 130  # Ctrl-C: no traceback
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == (f"jaxdem {job[0]}: interrupted; {tmp_path / 'cut.h5'} keeps every finished chunk: continue with "
                   f"jaxdem {job[0]} --resume {tmp_path / 'cut.h5'}")
    monkeypatch.setattr(io.RunFile, "append_series", original)
    assert len(io.read_run(tmp_path / "cut.h5")["series"]["mean_vx"]) == 3
    resumed = _cli_json(capsys, [job[0], "--resume", str(tmp_path / "cut.h5"), "--quiet", "--json"])
    for key in ("mean_vx", "regime", "phi_bulk", "stress_ratio", "bagnold_A", "vx", "phi"):
        assert resumed[key] == full[key], key
    if job[0] == "sweep":
        assert resumed["members"] == full["members"] == [[0, 20.0], [0, 26.0], [1, 20.0], [1, 26.0]]
    a, b = io.read_run(tmp_path / "full.h5"), io.read_run(tmp_path / "cut.h5")
    for key in a["series"]:
        assert np.array_equal(a["series"][key], b["series"][key]), key
    with h5py.File(tmp_path / "full.h5") as fa, h5py.File(tmp_path / "cut.h5") as fb:
        assert fa["checkpoint"].attrs.get("batch") == (4 if job[0] == "sweep" else None)
        for key in ("position", "velocity", "angular_velocity", "history", "step"):
            assert np.array_equal(fa["checkpoint"][key][()], fb["checkpoint"][key][()]), key


@pytest.mark.slow
def test_cli_sweep_and_bad_input(tmp_path, capsys):
    out = _cli_json(capsys, ["sweep", "--theta", "20:26:2", "--seeds", "0,1", *TINY,
                             "--out", str(tmp_path / "sweep.h5")])
    assert out["members"] == [[0, 20.0], [0, 26.0], [1, 20.0], [1, 26.0]]
    assert out["theta"] == [20.0, 26.0, 20.0, 26.0] and len(out["regime"]) == 4 and len(out["vx"]) == 4
    assert out["vx"][0] != out["vx"][2]  # different piles
    from jaxdem.app.cli import main
    assert main(["chute", *TINY, "--theta", "95", "--out", str(tmp_path / "x.h5")]) == 2
    assert "theta must be in [0, 90)" in capsys.readouterr().err


SHARDED_SWEEP = """
import json, sys, h5py, jax, numpy as np
from jaxdem import io
from jaxdem.app.cli import main


def run(out):
    job = ["sweep", "--theta", "20,24,28", "--lx", "4", "--ly", "4", "--height", "3", "--base", "ordered",
           "--settle-steps", "4000", "--steps", "1500", "--sample-every", "500", "--float64", "--quiet"]
    assert main([*job, "--out", out + "/full.h5"]) == 0
    original, calls = io.RunFile.append_series, []
    def interrupt(self, data, units=None):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return original(self, data, units)
    io.RunFile.append_series = interrupt
    try:
        main([*job, "--out", out + "/cut.h5"])
    except KeyboardInterrupt:
        pass
    finally:
        io.RunFile.append_series = original
    assert main(["sweep", "--resume", out + "/cut.h5", "--quiet"]) == 0
    x = {}
    for name in ("full", "cut"):
        with h5py.File(out + "/" + name + ".h5") as f:
            x[name] = f["checkpoint/position"][()].tolist()
    return dict(n=jax.device_count(), **x)


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1])))
"""


@pytest.mark.slow
def test_sweep_sharded_over_two_devices_matches_one(tmp_path):
    """With two (forced host) devices the 3-member sweep is padded to 4 and split across
    them; the result equals the one-device run, and a run interrupted after one of three
    chunks and resumed (`jaxdem sweep --resume`) equals the uninterrupted one bit for bit
    on either device count, with the padding member dropped from the checkpoint. The
    one-device run is this process's; the two-device one a subprocess (the device count
    is fixed at jax's start)."""
    (tmp_path / "1").mkdir()
    (tmp_path / "2").mkdir()
    script = {}
    exec(SHARDED_SWEEP, script)
    outs = [script["run"](str(tmp_path / "1"))]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", SHARDED_SWEEP, str(tmp_path / "2")], env=env,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    outs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    assert [o["n"] for o in outs] == [1, 2]
    for o in outs:
        full, cut = np.asarray(o["full"]), np.asarray(o["cut"])
        assert full.shape[0] == 3 and np.array_equal(full, cut)
    np.testing.assert_allclose(np.asarray(outs[1]["full"]), np.asarray(outs[0]["full"]), rtol=0, atol=1e-10)


DEVICES_SWEEP = ["sweep", "--theta", "20,28", "--lx", "4", "--ly", "4", "--height", "3", "--base", "ordered",
                 "--settle-steps", "4000", "--steps", "1500", "--sample-every", "500", "--float64", "--json"]


@pytest.mark.slow
def test_sweep_splits_the_cpu_into_devices_with_the_same_results(tmp_path, capsys):
    """`jaxdem sweep` in a process of its own runs its members on min(cores, members) CPU
    devices side by side (`backend.use_cpu_devices`), and the summary equals this
    process's one-device run of the same job; --devices asks for a count (more than the
    members is refused before any work); a program calling `main` after importing jax
    keeps its own devices, with a warning when --devices was given."""
    from jaxdem.app.cli import main
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert main([*DEVICES_SWEEP, "--devices", "2", "--out", str(tmp_path / "here.h5")]) == 0
    cap = capsys.readouterr()
    here = json.loads(cap.out.strip().splitlines()[-1])
    assert "--devices 2 not applied" in cap.err and jax.device_count() == 1
    script = ("import json, sys\nfrom jaxdem.app.cli import main\nrc = main(sys.argv[1:])\nimport jax\n"
              "print(json.dumps(dict(rc=rc, n=jax.device_count())))")
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    p = subprocess.run([sys.executable, "-c", script, *DEVICES_SWEEP, "--out", str(tmp_path / "own.h5")],
                       env=dict(env, JAX_PLATFORMS="cpu"), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = p.stdout.strip().splitlines()
    own, meta = json.loads(lines[-2]), json.loads(lines[-1])
    assert meta == dict(rc=0, n=min(cores, 2))
    assert ("run on 2 CPU devices side by side" in p.stderr) == (cores >= 2)
    assert own["members"] == here["members"] == [[0, 20.0], [0, 28.0]]
    for key in ("mean_vx", "phi_bulk", "vx", "phi"):
        np.testing.assert_allclose(np.asarray(own[key], float), np.asarray(here[key], float), rtol=1e-12, atol=1e-12,
                                   err_msg=key)
    assert main([*DEVICES_SWEEP, "--devices", "3", "--out", str(tmp_path / "x.h5")]) == 2
    assert "--devices 3: the run has 2 ensemble member(s); give 1 to 2" in capsys.readouterr().err
    assert not (tmp_path / "x.h5").exists()
    assert main([*DEVICES_SWEEP, "--devices", "0", "--out", str(tmp_path / "x.h5")]) == 2
    assert "--devices" in capsys.readouterr().err


@pytest.mark.slow
def test_chute_above_theta_max_accelerates_and_stays_finite(chute):
    """Hard case (#4): at 35 deg (above theta_max) the flow accelerates; nothing breaks:
    finite state, no grain lost through the base, no contact dropped (list error clean)."""
    res = CR.run_chute(CH.tilt(chute, 35.0), 40_000, sample_every=2000)
    s = res["state"]
    assert res["regime"] == "accelerating"
    v, t = res["series"]["mean_vx"], res["series"]["time"]
    half = len(v) // 2
    assert np.polyfit(t[half:], v[half:], 1)[0] > 0.01  # still accelerating at > 1% of g at the end
    for leaf in jax.tree.leaves(s):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    fr = np.asarray(s.frozen)
    x = np.asarray(s.position)
    assert x.shape == chute.state.position.shape and np.array_equal(fr, np.asarray(chute.state.frozen))
    assert x[~fr, 2].min() > x[fr, 2].min()  # none fell through the base
    assert int(s.neighbor.error.code) == 0
