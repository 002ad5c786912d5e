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
    final, _ = jd.rollout(scene, params, state, window, ensemble=True, scan=False)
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
        _, v = jd.rollout(scene, p, state, w, observe=FG.mean_vx, ensemble=True, scan=False)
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
