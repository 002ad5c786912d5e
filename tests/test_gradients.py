"""Gradients through collisions and rollouts (PHYSICS.md units; float64 via conftest.py).

Closed forms (two unit spheres, m_eff = 1/2, Hooke):
    w = sqrt(k_n/m_eff - gamma_n^2/4),  t_c = pi/w,  e_n = exp(-gamma_n pi / (2 w)).

Known limitation (see test_restitution_gradient_closed_form_fixed_dt, xfail): with the
default limit_damping=False the dashpot force at separation is -gamma_n m_eff v_n, not 0,
and a fixed-step integrator switches it off at a step boundary. At fixed dt the simulated
e_n(k_n) is therefore a sawtooth: smooth pieces joined by jumps of relative size
~gamma_n dt whenever t_c/dt passes an integer. Its derivative inside a piece
(what jax.grad and small finite differences see) differs from the closed form by O(1),
for any dt: d e_n/d k_n even has the wrong sign.
When dt is tied to t_c (fixed steps per contact, fixed entry phase) the sawtooth does not
move and the gradients follow the closed form. Scene(contact_edges="window") removes the
sawtooth (test_window_restitution_gradient_closed_form_fixed_dt).
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.scenes.collision import collision_setup, measure

K_N, GAMMA_N = 2e5, 50.0


def en_closed(k, g, m=0.5):
    return jnp.exp(-g * jnp.pi / (2.0 * jnp.sqrt(k / m - g * g / 4.0)))


def tc_closed(k, g, m=0.5):
    return jnp.pi / jnp.sqrt(k / m - g * g / 4.0)


def _with_normal(params, k, g):
    return params.replace(normal=jd.NormalParams(jnp.asarray(k, params.dt.dtype), jnp.asarray(g, params.dt.dtype)))


def fixed_dt_measure(div=100):
    """measure(...) as a function of (k_n, gamma_n) at the fixed dt = t_c(K_N, GAMMA_N)/div."""
    col = collision_setup(k_n=K_N, gamma_n=GAMMA_N, dt=float(tc_closed(K_N, GAMMA_N)) / div)

    def f(k, g, key):
        return measure(col, _with_normal(col.params, k, g))[key]
    return f


def _grad(f, key):
    return [float(a) for a in jax.jit(jax.grad(lambda k, g: f(k, g, key), argnums=(0, 1)))(
        jnp.float64(K_N), jnp.float64(GAMMA_N))]


def _central_fd(f, key, h=1e-5):
    fj = jax.jit(lambda k, g: f(k, g, key))
    hk, hg = K_N * h, GAMMA_N * h
    return [float((fj(K_N + hk, GAMMA_N) - fj(K_N - hk, GAMMA_N)) / (2 * hk)),
            float((fj(K_N, GAMMA_N + hg) - fj(K_N, GAMMA_N - hg)) / (2 * hg))]


def _closed_grad(cf):
    return [float(a) for a in jax.grad(cf, argnums=(0, 1))(K_N, GAMMA_N)]


def test_restitution_gradient_matches_finite_differences():
    """jax.grad of the simulated e_n equals central differences of the same function
    (relative step 1e-5, dt = t_c/100 fixed)."""
    f = fixed_dt_measure(100)
    g, fd = _grad(f, "e_n"), _central_fd(f, "e_n")
    # tolerance: rtol 1e-4 for d e_n/d k_n and d e_n/d gamma_n
    np.testing.assert_allclose(g, fd, rtol=1e-4)


@pytest.mark.xfail(strict=True, reason=(
    "engine: at fixed dt the simulated e_n is a sawtooth in k_n/gamma_n (dashpot force "
    "-gamma_n m_eff v_n is non-zero at separation and is cut at a step boundary, jumps "
    "~gamma_n dt), so d e_n/d k_n from jax.grad has the wrong sign (-2.76e-7 vs +2.75e-7) "
    "and d e_n/d gamma_n is 0.3% off, independent of dt"))
def test_restitution_gradient_closed_form_fixed_dt():
    """dt = t_c/200 fixed (e_n itself accurate to 1.4e-6 there)."""
    f = fixed_dt_measure(200)
    # tolerance: rtol 2e-3 against the derivative of the closed form
    np.testing.assert_allclose(_grad(f, "e_n"), _closed_grad(en_closed), rtol=2e-3)


@pytest.mark.parametrize("div", [100, 200])
def test_restitution_gradient_closed_form_fixed_steps_per_contact(div):
    """dt = t_c(k_n, gamma_n)/div inside the differentiated function and the initial gap
    0.5 dt v (entry phase 1/2): the step grid moves with the contact, e_n is smooth and
    its gradient follows the closed form (measured rel. error 4e-5 at div = 100)."""
    col = collision_setup(k_n=K_N, gamma_n=GAMMA_N, dt=float(tc_closed(K_N, GAMMA_N)) / div)

    def f(k, g, key):
        dt = tc_closed(k, g) / div
        params = _with_normal(col.params, k, g).replace(dt=dt)
        x = col.state.position.at[1, 0].set(1.0 + 0.5 * dt * 1.0)  # v_normal = 1
        return measure(col, params, col.state.replace(position=x))[key]

    # e_n itself: relative error <= 1e-4 at these resolutions
    assert abs(float(f(K_N, GAMMA_N, "e_n")) / float(en_closed(K_N, GAMMA_N)) - 1) <= 1e-4
    # tolerance: rtol 2e-3 for d e_n/d k_n and d e_n/d gamma_n
    np.testing.assert_allclose(_grad(f, "e_n"), _closed_grad(en_closed), rtol=2e-3)


def test_contact_time_gradient_closed_form():
    """t_c is measured from linearly interpolated zero crossings of the overlap, which are
    continuous in the parameters: d t_c/d k_n follows the closed form at fixed dt = t_c/100.
    Analytic: d t_c/d k_n = -(pi/2) (k/m - g^2/4)^(-3/2) / m."""
    f = fixed_dt_measure(100)
    g = _grad(f, "t_c")
    analytic = -0.5 * math.pi * (K_N / 0.5 - GAMMA_N ** 2 / 4) ** -1.5 / 0.5
    assert abs(_closed_grad(tc_closed)[0] / analytic - 1) < 1e-12  # jax.grad of the closed form
    # tolerance: rtol 1e-3 for d t_c/d k_n (measured 3e-5) and d t_c/d gamma_n (1e-4)
    np.testing.assert_allclose(g[0], analytic, rtol=1e-3)
    np.testing.assert_allclose(g[1], _closed_grad(tc_closed)[1], rtol=1e-3)


# ---------------------------------------------------------------- finite gradients
PAIR_SCENE = jd.Scene(box=(50.0, 50.0, 50.0), boundary="free", neighbor_method="all_pairs")


def _all_finite(tree):
    leaves = [np.asarray(a) for a in jax.tree_util.tree_leaves(tree)]
    return all(np.all(np.isfinite(a)) for a in leaves), leaves


def _pair_rollout_grad(scene, velocity, n_steps=300, **param_kw):
    """Two unit spheres exactly touching (distance 1.0 = R_0 + R_1, overlap exactly 0 at
    step 0), gradient of the final velocities w.r.t. every parameter."""
    kw = dict(k_n=K_N, gamma_n=GAMMA_N, dt=1e-4, gravity=(0.0, 0.0, 0.0))
    kw.update(param_kw)
    params = jd.make_params(scene, **kw)
    state = jd.init_state(scene, params, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), 0.5,
                          velocity=np.asarray(velocity, float))

    def loss(p):
        final, _ = jd.rollout(scene, p, state, n_steps)
        return final.velocity[0, 0] - final.velocity[1, 0] + jnp.sum(final.position)

    return params, jax.jit(loss), jax.jit(jax.grad(loss))(params)


def test_gradients_finite_at_rest_exactly_touching():
    """Overlap exactly 0 at every step (no motion): gradients finite and zero."""
    _, _, g = _pair_rollout_grad(PAIR_SCENE, [[0, 0, 0], [0, 0, 0]], n_steps=50, gamma_t=10.0)
    finite, _ = _all_finite(g)
    assert finite, g
    # material parameters: exactly zero, no contact force ever acts (tolerance 0); dt and
    # gravity do move the grains, so only finiteness is asked of those
    material = jax.tree_util.tree_leaves((g.normal, g.tangential))
    assert all(np.all(np.asarray(a) == 0) for a in material), g


@pytest.mark.parametrize("model", ["hooke", "hertz"])
def test_gradients_finite_collision_from_zero_overlap(model):
    """Approaching from exactly zero overlap, head-on with friction on (zero tangential
    velocity: |F_t| = 0, the Coulomb-cap branch at 0/0), then a full collision."""
    scene = PAIR_SCENE.replace(normal=model)
    params, loss, g = _pair_rollout_grad(scene, [[1.0, 0, 0], [0, 0, 0]], gamma_t=10.0)
    finite, _ = _all_finite(g)
    assert finite, g
    # the grains did collide: d(loss)/d k_n is non-zero; mu, k_t, gamma_t play no role
    # head-on: their gradients are finite (above), mu's exactly zero (never at the cap),
    # k_t's and gamma_t's at round-off (n = d/|d| is a unit vector only to 1 ulp, so v_t
    # is ~1e-16 v): relative sensitivities p dL/dp below 1e-10 of k_n dL/dk_n
    assert g.normal.k_n != 0
    assert g.tangential.mu == 0
    scale = abs(float(g.normal.k_n) * K_N)
    assert abs(float(g.tangential.k_t * params.tangential.k_t)) <= 1e-10 * scale
    assert abs(float(g.tangential.gamma_t * params.tangential.gamma_t)) <= 1e-10 * scale
    # and d/d k_n agrees with central differences (relative step 1e-6; rtol 1e-4)
    h = 1e-6 * K_N
    plus = params.replace(normal=jd.NormalParams(params.normal.k_n + h, params.normal.gamma_n))
    minus = params.replace(normal=jd.NormalParams(params.normal.k_n - h, params.normal.gamma_n))
    fd = (float(loss(plus)) - float(loss(minus))) / (2 * h)
    np.testing.assert_allclose(float(g.normal.k_n), fd, rtol=1e-4)


def test_gradients_finite_sphere_exactly_touching_wall():
    scene = jd.Scene(box=(50.0, 50.0, 50.0), boundary="free", walls=(jd.PlaneWall((0.0, 0.0, 1.0)),),
                     neighbor_method="all_pairs")
    params = jd.make_params(scene, k_n=K_N, gamma_n=GAMMA_N, gamma_t=10.0, dt=1e-4, gravity=(0.0, 0.0, -1.0))
    state = jd.init_state(scene, params, np.array([[0.0, 0.0, 0.5]]), 0.5)  # overlap exactly 0

    def loss(p):
        final, _ = jd.rollout(scene, p, state, 300)
        return final.velocity[0, 2] + final.position[0, 2]

    g = jax.jit(jax.grad(loss))(params)
    finite, _ = _all_finite(g)
    assert finite, g
    assert g.normal.k_n != 0  # it does settle onto the wall


def test_gradients_finite_when_contact_starts_on_a_step():
    """entry_phase = 1 with dt = 2^-14 and v = 1: the gap 2^-14 closes exactly at the
    first step (overlap exactly 0 in floating point), the contact starts one step later."""
    col = collision_setup(k_n=K_N, gamma_n=GAMMA_N, mu=0.5, dt=2.0 ** -14, entry_phase=1.0)
    first, _ = jd.rollout(col.scene, col.params, col.state, 1)
    d = np.asarray(first.position[0] - first.position[1])
    assert np.linalg.norm(d) == 1.0  # exactly touching after one step

    def f(p):
        out = measure(col, p)
        return out["e_n"] + out["t_c"]

    g = jax.jit(jax.grad(f))(col.params)
    finite, _ = _all_finite(g)
    assert finite, g
    assert g.normal.k_n != 0 and g.normal.gamma_n != 0


# ---------------------------------------------------------------- contact_edges="window"
@pytest.mark.slow
def test_window_restitution_gradient_closed_form_fixed_dt():
    """With contact forces weighted by their impulse window, e_n is smooth in the
    parameters at a FIXED dt = t_c/200 (same check that the sampled default fails)."""
    col = collision_setup(k_n=K_N, gamma_n=GAMMA_N, dt=float(tc_closed(K_N, GAMMA_N)) / 200,
                          contact_edges="window")

    def f(k, g, key):
        return measure(col, _with_normal(col.params, k, g))[key]

    # tolerance: rtol 2e-3 against the derivative of the closed form
    np.testing.assert_allclose(_grad(f, "e_n"), _closed_grad(en_closed), rtol=2e-3)
    # and jax.grad equals central differences of the same function (rtol 1e-4)
    np.testing.assert_allclose(_grad(f, "e_n"), _central_fd(f, "e_n"), rtol=1e-4)


def test_window_restitution_smooth_in_k_n():
    """Fixed dt = 1e-4: e_n(k_n) over a range where t_c/dt crosses two integers is
    monotone (the closed form increases with k_n), unlike the sampled default."""
    ks = np.linspace(2.0e5, 2.04e5, 9)
    out = {}
    for edges in ("sampled", "window"):
        col = collision_setup(k_n=K_N, gamma_n=GAMMA_N, dt=1e-4, contact_edges=edges)
        fn = jax.jit(lambda k: measure(col, _with_normal(col.params, k, jnp.float64(GAMMA_N)))["e_n"])
        out[edges] = np.array([float(fn(jnp.float64(k))) for k in ks])
    assert np.all(np.diff(out["window"]) > 0), out["window"]
    assert not np.all(np.diff(out["sampled"]) > 0)  # the sawtooth this mode removes
    closed = np.array([float(en_closed(k, GAMMA_N)) for k in ks])
    # relative error <= 1e-4 at every k_n (dt = 1e-4 ~ t_c/50, non-integer ratios)
    assert np.max(np.abs(out["window"] / closed - 1)) <= 1e-4
