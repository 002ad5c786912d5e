"""Gradient estimators of the steady chute velocity (calibrate/flow_gradients.py).

Fast: the forward-mode responses the estimators are made of against central finite
differences of the same window quantities (float64, small steps), NaN-free gradients,
and the jackknife against the standard error of a mean. No estimator of dV/dmu passed
its validation against paired finite differences of steady V
(experiments/results/flow_rule_gradients.md), so none is asserted against one here.
"""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from calibrate import flow_gradients as FG
from jaxdem.scenes import chute as CH

DT = 6.25e-4  # t_c / 25 for k_n = 2e4, gamma_n = 50
MATERIAL = dict(k_n=2e4, gamma_n=50.0, mu=0.5, dt=DT)


@pytest.fixture(scope="module")
def flowing():
    """Two states of a small flowing chute (ordered base, 4 x 4 d, h = 5), 0.25 tau apart,
    after 1 tau of flow at 26 deg: (scene, params (2,), state (2,))."""
    chute = CH.build(CH.ChuteConfig(theta=26.0, height=5.0, lx=4.0, ly=4.0, base="ordered", seed=1),
                     settle_steps=60_000, **MATERIAL)
    s1, _, _ = jd.run(chute.scene, chute.params, chute.state, 1600, chunk=400)
    s2, _, _ = jd.run(chute.scene, chute.params, s1, 400, chunk=400)
    members = [dataclasses.replace(chute, state=s) for s in (s1, s2)]
    scene, params, state, _ = CH.ensemble(members)
    return scene, params, state


@functools.partial(jax.jit, static_argnums=(0, 3))
def _window_accel(scene, params, state, window):
    """A = (V(W) - V(0)) / (W dt) per member, without derivatives."""
    final, _ = jd.rollout(scene, params, state, window, ensemble=True)
    return (jax.vmap(FG.mean_vx)(final) - jax.vmap(FG.mean_vx)(state)) / (window * DT)


def test_acceleration_responses_match_finite_differences(flowing):
    scene, params, state = flowing
    w = 48
    r = FG.acceleration_responses(scene, params, state, ("mu", "gamma_n"), w)
    h_mu, h_g, h_eps = 1e-6, 1e-4, 1e-6
    fd = {}
    for name, h in (("mu", h_mu), ("gamma_n", h_g)):
        p0 = np.asarray(FG.parameter(params, name))
        up, down = (FG.with_parameters(params, {name: p0 + s * h}) for s in (1, -1))
        fd[name] = (_window_accel(scene, up, state, w) - _window_accel(scene, down, state, w)) / (2 * h)
    scaled = lambda f: jax.vmap(FG.scale_flow)(state, jnp.full(2, f))
    fd_eps = (_window_accel(scene, params, scaled(1 + h_eps), w) - _window_accel(scene, params, scaled(1 - h_eps), w)) \
        / (2 * h_eps)
    # float64 central differences at steps 1e-6 (1e-4 for gamma_n = 50): truncation and
    # round-off are far below 1e-4 relative; a contact event moved across a step boundary
    # by the perturbation would show as an O(1) jump (the note's non-smoothness)
    np.testing.assert_allclose(r["dA_dp"][:, 0], fd["mu"], rtol=1e-4)
    np.testing.assert_allclose(r["dA_dp"][:, 1], fd["gamma_n"], rtol=1e-4)
    np.testing.assert_allclose(r["dA_deps"], fd_eps, rtol=1e-4)
    np.testing.assert_allclose(r["A"], _window_accel(scene, params, state, w), rtol=1e-10)


def test_windowed_gradient_matches_finite_differences(flowing):
    scene, params, state = flowing
    w = 48
    g = FG.windowed_gradient(scene, params, state, ("mu",), w)
    h = 1e-6
    p0 = np.asarray(FG.parameter(params, "mu"))

    @jax.jit
    def vbar(p):
        _, v = jd.rollout(scene, p, state, w, observe=FG.mean_vx, ensemble=True)
        return v.mean(axis=0)

    fd = (vbar(FG.with_parameters(params, {"mu": p0 + h})) - vbar(FG.with_parameters(params, {"mu": p0 - h}))) / (2 * h)
    np.testing.assert_allclose(g.members["dV_dp"][:, 0], fd, rtol=1e-4)  # as above


def test_implicit_gradient_is_finite(flowing):
    scene, params, state = flowing
    g = FG.implicit_gradient(scene, params, state, ("mu", "gamma_n"), window=48)
    for name in ("mu", "gamma_n"):
        assert np.isfinite(g.value[name]) and np.isfinite(g.sem[name])
    assert all(np.all(np.isfinite(v)) for v in g.members.values())
    assert g.particle_steps == 2 * 48 * int(np.sum(~np.asarray(state.frozen[0])))


def test_jackknife_of_a_mean_is_its_standard_error():
    x = np.random.default_rng(0).normal(size=(12, 2))
    value, se = FG.jackknife(lambda m: m, [x])
    np.testing.assert_allclose(value, x.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(se, x.std(axis=0, ddof=1) / np.sqrt(12), rtol=1e-12)
    # groups of equal size: the jackknife of the group means
    groups = np.repeat(np.arange(4), 3)
    _, se_g = FG.jackknife(lambda m: m, [x], groups)
    means = x.reshape(4, 3, 2).mean(axis=1)
    np.testing.assert_allclose(se_g, means.std(axis=0, ddof=1) / 2, rtol=1e-12)


def test_with_parameters_refuses_unknown_names(flowing):
    _, params, _ = flowing
    with pytest.raises(ValueError, match="unknown parameter"):
        FG.with_parameters(params, {"friction": 0.3})
    with pytest.raises(ValueError, match="no rolling"):
        FG.parameter(params, "mu_roll")



def test_paired_implicit_numerator_is_the_paired_difference(flowing):
    """The paired implicit estimate's numerator from the runs at mu +- delta over (0, T]
    is the paired FD with no relaxation averaged over the same T (the same runs), and
    its estimate is -<num>/<den>."""
    scene, params, state = flowing
    est = FG.paired_implicit_gradient(scene, params, state, "mu", delta=0.05, eps=0.1, window_steps=400,
                                      sample_every=100)
    fd = FG.paired_difference(scene, params, state, "mu", delta=0.05, relax_steps=0, average_steps=400,
                              sample_every=100)
    np.testing.assert_allclose(est.members["num"], (fd.members["V_plus"] - fd.members["V_minus"]) / 0.1, rtol=1e-9)
    np.testing.assert_allclose(est.value["mu"], -est.members["num"].mean() / est.members["den"].mean(), rtol=1e-12)
    assert np.all(np.isfinite(est.members["den"]))


def test_held_accelerations_hold_V_and_measure_the_free_acceleration(flowing):
    """Each held segment is the free steps followed by one uniform shift of the mobile
    grains' x velocities back to the target: its A is the free window acceleration from
    the held state, and the mean velocity ends at the target."""
    scene, params, state = flowing
    k = 40
    v0 = jax.vmap(FG.mean_vx)(state)
    final, accel, code = FG.held_accelerations(scene, params, state, v0, 3, k)
    np.testing.assert_allclose(jax.vmap(FG.mean_vx)(final), v0, rtol=0, atol=1e-12)
    held = state
    for seg in range(3):
        np.testing.assert_allclose(accel[seg], _window_accel(scene, params, held, k), rtol=1e-9, atol=1e-12)
        moved, _ = jd.rollout(scene, params, held, k, ensemble=True)
        held, shift = jax.vmap(FG.hold_mean_vx)(moved, v0)
        np.testing.assert_allclose(-shift / (k * DT), accel[seg], rtol=1e-12)
        frozen_v = np.asarray(held.velocity)[np.asarray(held.frozen)]
        np.testing.assert_array_equal(frozen_v, np.asarray(moved.velocity)[np.asarray(moved.frozen)])
    assert int(np.max(np.asarray(code))) == 0
    assert np.all(np.abs(np.asarray(accel)) > 0)  # a flowing chute is never exactly balanced


def test_held_implicit_gradient_is_built_from_its_runs(flowing):
    """The held implicit estimate is -<dA/dmu>/<dA/dV> of the held accelerations of its
    runs: mu +- 20% held at V0, and the flow scaled by 1 +- eps held at V0 (1 +- eps)
    (each run recomputed here with held_accelerations)."""
    scene, params, state = flowing
    k, n, settle, eps = 40, 400, 80, 0.1
    g = FG.held_implicit_gradient(scene, params, state, ("mu",), rel_delta=0.2, eps=eps, window_steps=n,
                                  settle_steps=settle, hold_every=k, windows=[(0, n), (settle, n)])
    v0 = np.asarray(jax.vmap(FG.mean_vx)(state))
    mu0 = np.asarray(FG.parameter(params, "mu"))

    def held_mean(p, s, target):
        _, a, _ = FG.held_accelerations(scene, p, s, jnp.asarray(target), n // k, k)
        return np.asarray(a)[settle // k:].mean(axis=0)

    a_plus, a_minus = (held_mean(FG.with_parameters(params, {"mu": mu0 * (1 + s * 0.2)}), state, v0) for s in (1, -1))
    e_plus, e_minus = (held_mean(params, jax.vmap(FG.scale_flow)(state, jnp.full(2, 1 + s * eps)), v0 * (1 + s * eps))
                       for s in (1, -1))
    dA_dmu = (a_plus - a_minus) / (2 * 0.2 * mu0)
    dA_dV = (e_plus - e_minus) / (2 * eps * v0)
    np.testing.assert_allclose(g.members["dA_dp"][:, 0], dA_dmu, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(g.members["dA_dV"], dA_dV, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(g.value["mu"], -dA_dmu.mean() / dA_dV.mean(), rtol=1e-8)
    assert g.settings["by_window"][1]["value"][0] == pytest.approx(g.value["mu"], rel=1e-12)
    assert np.isfinite(g.sem["mu"]) and g.particle_steps == 2 * 4 * n * int(np.sum(~np.asarray(state.frozen)[0]))


def test_theta_is_the_tilt_of_gravity_and_its_held_response_is_g_cos_theta(flowing):
    """THETA reads and sets the tilt of Params.gravity (degrees, |g| kept). With V held,
    the first k steps' response of A to the tilt is gravity's, g cos(theta) per radian,
    times 1 - 1/(2k): the state's stored force, which the first half kick of velocity
    Verlet uses, still has the old gravity (closed form; the contacts have not moved yet:
    their damping's response is the rest, a property of the state: 1.0e-3 and 1.1e-3 on
    this fixture's two realisations so far, 1.0-1.8e-3 on starts moved by 1e-12 d with
    the code of 2026-12-24 before the slot rounding and with a flat pair kernel tried
    that day; bound 3e-3)."""
    scene, params, state = flowing
    np.testing.assert_allclose(FG.parameter(params, "theta"), [26.0, 26.0], rtol=1e-12)
    turned = FG.with_parameters(params, {"theta": jnp.asarray([24.0, 30.0])})
    np.testing.assert_allclose(turned.gravity, CH.gravity(jnp.asarray([24.0, 30.0])), atol=1e-15)
    for k in (2, 4):
        g = FG.held_implicit_gradient(scene, params, state, ("mu", "theta"), theta_delta=0.5, window_steps=k,
                                      settle_steps=0, hold_every=k)
        np.testing.assert_allclose(g.members["dA_dp"][:, 1], np.cos(np.deg2rad(26.0)) * np.pi / 180 * (1 - 0.5 / k),
                                   rtol=3e-3)


def test_hold_profile_sets_every_slab_mean_and_reports_the_change_of_V(flowing):
    """After `hold_profile` every occupied slab's mean x velocity is its target (the
    start profile scaled by 1.1 here), the mean shift is the change of V, frozen grains
    and the other velocity components are untouched; empty slabs take the nearest
    occupied slab's value below them."""
    scene, params, state = flowing
    s = jax.tree.map(lambda a: a[0], state)
    z = np.asarray(s.position[:, 2])[~np.asarray(s.frozen)]
    n = int(np.ceil(z.max())) + 3
    profile = FG.velocity_profile(s, 1.0, n)
    occupied = np.bincount(np.clip(np.floor(z).astype(int), 0, n - 1), minlength=n) > 0
    assert not occupied[-1] and profile[-1] == profile[np.flatnonzero(occupied)[-1]]
    held, dv = FG.hold_profile(s, 1.1 * profile, 1.0)
    np.testing.assert_allclose(np.asarray(FG.velocity_profile(held, 1.0, n))[occupied],
                               1.1 * np.asarray(profile)[occupied], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(dv, FG.mean_vx(held) - FG.mean_vx(s), rtol=1e-12)
    frozen = np.asarray(s.frozen)
    np.testing.assert_array_equal(np.asarray(held.velocity)[frozen], np.asarray(s.velocity)[frozen])
    np.testing.assert_array_equal(np.asarray(held.velocity)[:, 1:], np.asarray(s.velocity)[:, 1:])
    # a held segment: the free steps, then each grain shifted by its slab's target minus its
    # slab's mean (numpy, slabs of the moved grains); A = -(mean shift) / (k dt)
    k = 40
    target = jax.vmap(lambda t: FG.velocity_profile(t, 1.0, n))(state)
    _, accel, _ = FG.held_accelerations(scene, params, state, target, 1, k, 1.0)
    moved, _ = jd.rollout(scene, params, state, k, ensemble=True)
    for b in range(2):
        mobile = ~np.asarray(moved.frozen[b])
        vx = np.asarray(moved.velocity[b])[mobile, 0]
        slab = np.clip(np.floor(np.asarray(moved.position[b])[mobile, 2]).astype(int), 0, n - 1)
        means = {j: vx[slab == j].mean() for j in np.unique(slab)}
        shift = np.mean([np.asarray(target[b])[j] - means[j] for j in slab])
        np.testing.assert_allclose(accel[0, b], -shift / (k * DT), rtol=1e-9)
