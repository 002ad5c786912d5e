"""The energy functions (`jaxdem.analysis.energy`): closed forms of each term, and the
contact energy's gradient against the engine's own contact forces (F = -dE/dx for an
undamped contact at rest), NaN-free at zero overlap."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import analysis as A

jax.config.update("jax_enable_x64", True)

MODELS = {"hooke": lambda k, d, r_eff: 0.5 * k * d ** 2,
          "hertz": lambda k, d, r_eff: 0.4 * k * d ** 2.5,
          "hertz_lammps": lambda k, d, r_eff: 0.4 * k * np.sqrt(r_eff) * d ** 2.5}


def _pair(model, overlap, friction=False, wall=False):
    scene = jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", normal=model, friction=friction,
                     walls=(jd.PlaneWall(),) if wall else ())
    params = jd.make_params(scene, k_n=2e5, gamma_n=0.0, gamma_t=0.0, mu=0.5, dt=1e-5, gravity=(0.0, 0.0, -1.0),
                            dtype=jnp.float64)
    z = 0.5 - overlap if wall else 5.0
    x = np.array([[4.0, 5.0, z], [5.0 - overlap + (0.0 if not wall else 3.0), 5.0, 5.0]])
    state = jd.init_state(scene, params, x, 0.5, dtype=jnp.float64, force_dt=True)
    return scene, params, state


@pytest.mark.parametrize("model", sorted(MODELS))
@pytest.mark.parametrize("wall", [False, True])
def test_contact_energy_closed_form_and_gradient(model, wall):
    """One contact at overlap 1e-3 d: E = k d^2/2 (Hooke), (2/5) k d^(5/2) (Hertz), with
    k sqrt(R_eff) for LAMMPS's Hertz (R_eff = 1/4 for a pair, 1/2 on a wall); the pair
    counted once although both grains list it. -dE/dx (jax.grad of `contact_energy`) is
    the engine's contact force on each grain (`init_state`'s force minus gravity;
    undamped, at rest), and finite at zero overlap (touching grains)."""
    delta = 1e-3
    for overlap in (delta, 0.0):
        scene, params, state = _pair(model, overlap, wall=wall)
        energy = lambda x: A.contact_energy(scene, params, state.replace(position=x))
        want = MODELS[model](2e5, overlap, 0.5 if wall else 0.25)
        assert float(energy(state.position)) == pytest.approx(want, rel=1e-9, abs=1e-300)
        grad = jax.grad(energy)(state.position)
        contact_force = state.force - state.mass[:, None] * params.gravity[None, :]
        assert np.all(np.isfinite(np.asarray(grad)))
        np.testing.assert_allclose(-np.asarray(grad), np.asarray(contact_force), rtol=1e-9, atol=1e-9 * 2e5 * delta)
    assert float(jnp.max(jnp.abs(contact_force))) == 0.0  # touching: no force, no energy


def test_tangential_spring_energy():
    """A stored tangential spring s adds k_t |s|^2 / 2 once per pair (both rows hold it)."""
    scene, params, state = _pair("hooke", 1e-3, friction=True)
    s = np.zeros(state.history.shape)
    slot = np.argmax(np.asarray(state.neighbor.idx) < 2, axis=1)  # each grain's slot of its partner
    s[0, slot[0]] = [0.0, 2e-4, 0.0]
    s[1, slot[1]] = [0.0, -2e-4, 0.0]
    state = state.replace(history=jnp.asarray(s))
    k_t = float(params.tangential.k_t)
    got = float(A.contact_energy(scene, params, state))
    assert got == pytest.approx(0.5 * 2e5 * 1e-6 + 0.5 * k_t * 4e-8, rel=1e-9)


def test_kinetic_and_gravitational_energy_skip_frozen_grains():
    scene = jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", friction=True, max_diameter=1.2)
    params = jd.make_params(scene, k_n=2e5, gamma_n=50.0, dt=1e-4, gravity=(0.3, 0.0, -0.9), dtype=jnp.float64)
    x = np.array([[2.0, 2.0, 2.0], [6.0, 6.0, 6.0], [4.0, 4.0, 8.0]])
    v = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 3.0], [5.0, 5.0, 5.0]])
    w = np.array([[0.0, 0.0, 4.0], [1.0, 0.0, 0.0], [7.0, 0.0, 0.0]])
    state = jd.init_state(scene, params, x, np.array([0.5, 0.6, 0.5]), mass=np.array([1.0, 2.0, 1.0]), velocity=v,
                          angular_velocity=w, frozen=np.array([False, False, True]), dtype=jnp.float64)
    trans, rot = (float(e) for e in A.kinetic_energy(state))
    assert trans == pytest.approx(0.5 * 1.0 * 5.0 + 0.5 * 2.0 * 9.0, rel=1e-12)
    assert rot == pytest.approx(0.5 * 0.4 * 0.25 * 16.0 + 0.5 * 0.4 * 2.0 * 0.36 * 1.0, rel=1e-12)
    g = np.array([0.3, 0.0, -0.9])
    assert float(A.gravitational_energy(params, state)) == pytest.approx(-(x[0] @ g) - 2.0 * (x[1] @ g), rel=1e-12)
