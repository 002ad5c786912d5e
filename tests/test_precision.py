"""Compensated positions (`Scene(compensated_positions=True)`): float32 geometry that does
not depend on where in the box it happens.

In float32 a position x is stored to ulp(|x|) (7.6e-6 d at |x| = 64-128 d): an increment
dt v below ulp/2 is lost, and an overlap is a difference of two rounded positions. With
compensation the rounding error of every position is kept in `State.position_residual`
(TwoSum) and added back to every branch vector and wall height, so the exact position
x + residual follows the integrator as float64 would, and a branch vector of length ~1 d
is good to ~ulp(1) = 1.2e-7 d wherever the pair is.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

F32 = jnp.float32
ULP1 = float(np.spacing(np.float32(1.0)))  # 1.19e-7


def _exact(state):
    """Position + residual in float64 (the compensated position), or the position."""
    x = np.asarray(state.position, np.float64)
    return x if state.position_residual is None else x + np.asarray(state.position_residual, np.float64)


@pytest.mark.parametrize("x0", [0.5, 63.9999, 999.0])
def test_slow_drift_is_not_lost_to_rounding(x0):
    """A free grain at speed v = 1e-3 d/tau, dt = 1e-4 (dt v = 1e-7 d, below ulp(64)/2):
    after 3000 steps the compensated position is x0 + 3000 dt v to 1e-9 d (x0 = 63.9999
    crosses the periodic boundary at 64 d: the wrap's rounding is kept too); the plain
    float32 grain at |x| >= 64 does not move at all."""
    n, v, dt = 3000, 1e-3, 1e-4
    moved = {}
    for compensated in (False, True):
        scene = jd.Scene(box=(64.0, 64.0, 2000.0), boundary="periodic", friction=False,
                         compensated_positions=compensated)
        params = jd.make_params(scene, k_n=2e5, gamma_n=0.0, dt=dt, gravity=(0, 0, 0), dtype=F32)
        state = jd.init_state(scene, params, [[x0, 1.0, x0]], 0.5, velocity=[[v, -v, v]], dtype=F32)
        assert (state.position_residual is not None) == compensated
        final, _ = jd.rollout(scene, params, state, n)
        d = _exact(final)[0] - np.array([x0, 1.0, x0])
        moved[compensated] = d - np.array([64.0, 64.0, 2000.0]) * np.round(d / np.array([64.0, 64.0, 2000.0]))
    expect = n * dt * np.array([v, -v, v])
    np.testing.assert_allclose(moved[True], expect, rtol=0, atol=1e-9)
    if x0 > 60:  # the premise: plain float32 loses these increments (x and z at |x| >= 64)
        assert abs(moved[False][2] - expect[2]) > 0.5 * expect[2]


def _pair_force_error(compensated, X, delta, samples=16, seed=0):
    """Largest relative error of the normal force of `samples` static unit pairs with overlap
    `delta` at |x| ~ X (X + U(0, 1) along x), float32, against k_n delta of the inputs."""
    rng = np.random.default_rng(seed)
    x0 = X + rng.uniform(0.0, 1.0, samples)
    pos = np.zeros((2 * samples, 3))
    pos[0::2, 0], pos[1::2, 0] = x0, x0 + 1.0 - delta
    pos[:, 1] = np.repeat(3.0 * np.arange(samples), 2)
    exact = 1.0 - (pos[1::2, 0] - pos[0::2, 0])
    scene = jd.Scene(box=(2 * X + 10, 3.0 * samples + 10, 10.0), boundary="free", friction=False,
                     neighbor_method="all_pairs", compensated_positions=compensated)
    params = jd.make_params(scene, k_n=2e5, gamma_n=0.0, gravity=(0, 0, 0), dtype=F32)
    state = jd.init_state(scene, params, pos, 0.5, dtype=F32)
    f = -np.asarray(state.force, np.float64)[0::2, 0]
    return float(np.max(np.abs(f - 2e5 * exact) / (2e5 * exact)))


def test_contact_force_does_not_depend_on_where_the_pair_is():
    """Static pairs with overlap 1e-4 d at |x| ~ 1..1000 d in float32: compensated, the
    force is within 3 ulp(1)/delta (the branch vector's and the sqrt's rounding, 0.36%) at
    every |x|; plain float32 is off by more than that at |x| ~ 100 d (ulp 7.6e-6 d)."""
    delta = 1e-4
    bound = 3 * ULP1 / delta
    for X in (1.0, 10.0, 100.0, 1000.0):
        assert _pair_force_error(True, X, delta) < bound, X
    assert _pair_force_error(False, 100.0, delta) > 5 * bound


def _stack(compensated, z_wall, dtype, steps):
    """Three unit grains stacked on the plane wall z = z_wall at their closed-form rest
    (Hooke, g = 1 down: overlaps 3 m g/k_n with the wall, 2 m g/k_n and m g/k_n between
    grains), run `steps`; returns the largest |v| (d/tau) and the exact positions."""
    k_n = 2e5
    scene = jd.Scene(box=(10.0, 10.0, 4 * z_wall + 10), boundary="free", friction=False,
                     walls=(jd.PlaneWall((0.0, 0.0, 1.0)),), neighbor_method="all_pairs",
                     compensated_positions=compensated)
    params = jd.make_params(scene, k_n=k_n, gamma_n=0.0, dt=1e-4, gravity=(0, 0, -1.0),
                            wall_offset=(z_wall,), dtype=dtype)
    z1 = z_wall + 0.5 - 3 / k_n
    z = np.array([z1, z1 + 1 - 2 / k_n, z1 + 2 - 3 / k_n])
    pos = np.stack([np.full(3, 5.0), np.full(3, 5.0), z], axis=1)
    state = jd.init_state(scene, params, pos, 0.5, dtype=dtype)
    final, _ = jd.rollout(scene, params, state, steps)
    return float(np.abs(np.asarray(final.velocity, np.float64)).max()), _exact(final)[:, 2] - z


def test_resting_stack_stays_at_rest_far_from_the_origin():
    """The closed-form rest of a 3-grain stack on a wall at z = 100 d (overlaps 5e-6 to
    1.5e-5 d, below ulp(100) = 7.6e-6 d): float64 keeps it at rest; compensated float32
    too (|v| < 1e-4, the rest positions held to 1e-7 d); plain float32 cannot even place
    the grains at their rest overlaps and sets the stack oscillating (|v| > 1e-3)."""
    v64, dz64 = _stack(False, 100.0, jnp.float64, 2000)
    v_comp, dz_comp = _stack(True, 100.0, F32, 2000)
    v_plain, _ = _stack(False, 100.0, F32, 2000)
    assert v64 < 1e-8
    assert v_comp < 1e-4 and np.abs(dz_comp).max() < 1e-7
    assert v_plain > 1e-3


def test_compensated_run_equals_float64_far_better_than_plain_float32():
    """Two grains colliding head-on over a wall at |x| ~ 500 d: the compensated float32
    trajectory is within 1e-6 d of float64's after the collision, the plain one not
    within 1e-5 d (its positions cannot resolve the overlaps of the contact)."""
    def run(compensated, dtype):
        scene = jd.Scene(box=(2000.0, 2000.0, 2000.0), boundary="free", friction=True,
                         walls=(jd.PlaneWall((0.0, 0.0, 1.0)),), neighbor_method="all_pairs",
                         compensated_positions=compensated)
        params = jd.make_params(scene, k_n=2e5, gamma_n=50.0, mu=0.5, dt=1e-4, gravity=(0, 0, -1.0),
                                wall_offset=(500.0,), dtype=dtype)
        pos = [[500.25, 500.5, 500.5 + 1e-3], [501.25 + 1e-3, 500.6, 500.52]]
        vel = [[1.0, 0.3, -0.5], [-1.0, 0.0, 0.0]]
        state = jd.init_state(scene, params, pos, 0.5, velocity=vel, dtype=dtype)
        final, _ = jd.rollout(scene, params, state, 400)
        return _exact(final)
    ref = run(False, jnp.float64)
    assert np.abs(run(True, F32) - ref).max() < 1e-6
    assert np.abs(run(False, F32) - ref).max() > 1e-5


def test_compensated_rollout_gradient_matches_finite_differences():
    """d(final mean v_z)/d(k_n, gamma_n, mu) through 300 steps of a grain landing on a
    wall and a second on it, both contacts starting at zero overlap with zero tangential
    velocity (float64, compensated): AD equals central differences (relative step 1e-6),
    and is NaN-free."""
    scene = jd.Scene(box=(10.0, 10.0, 300.0), boundary="free", walls=(jd.PlaneWall((0.0, 0.0, 1.0)),),
                     neighbor_method="all_pairs", compensated_positions=True)
    base = jd.make_params(scene, k_n=2e5, gamma_n=50.0, mu=0.5, dt=1e-4, gravity=(0, 0, -1.0),
                          wall_offset=(100.0,))
    state = jd.init_state(scene, base, [[5.0, 5.0, 100.5], [5.0, 5.0, 101.5]], 0.5,
                          velocity=[[0.0, 0.0, -1.0], [0.2, 0.0, -1.0]])

    def observable(x):
        p = base.replace(normal=jd.NormalParams(x[0], x[1]), tangential=dataclasses.replace(base.tangential, mu=x[2]))
        final, _ = jd.rollout(scene, p, state, 300)
        return jnp.mean(final.velocity[:, 2]) + jnp.mean(final.velocity[:, 0])

    x0 = jnp.array([2e5, 50.0, 0.5])
    grad = np.asarray(jax.jit(jax.grad(observable))(x0))
    assert np.all(np.isfinite(grad))
    f = jax.jit(observable)
    fd = []
    for i in range(3):
        h = float(x0[i]) * 1e-6
        e = jnp.zeros(3).at[i].set(h)
        fd.append(float((f(x0 + e) - f(x0 - e)) / (2 * h)))
    # tolerance: rtol 1e-4 (central differences at 1e-6 relative in float64)
    np.testing.assert_allclose(grad, fd, rtol=1e-4)


def test_exports_write_the_compensated_position(tmp_path):
    """A LAMMPS data file of a compensated float32 state holds position + residual (to
    float64 round-off), and a compensated scene built from the file gets back the same
    float32 position and residual."""
    from jaxdem import io
    scene = jd.Scene(box=(64.0, 64.0, 64.0), boundary="periodic", friction=False, compensated_positions=True,
                     neighbor_method="all_pairs")
    params = jd.make_params(scene, k_n=2e5, gamma_n=0.0, dt=1e-4, gravity=(0, 0, 0), dtype=F32)
    state = jd.init_state(scene, params, [[63.9, 1.0, 40.0], [10.0, 20.0, 30.0]], 0.5,
                          velocity=[[1e-3, -1e-3, 3e-4], [0.5, 0.2, -0.1]], dtype=F32)
    state, _ = jd.rollout(scene, params, state, 2000)
    assert np.abs(np.asarray(state.position_residual)).max() > 0
    io.write_lammps_data(tmp_path / "c.data", state, scene)
    data = io.read_lammps_data(tmp_path / "c.data")
    np.testing.assert_allclose(data["position"], _exact(state), rtol=0, atol=1e-13)
    back = jd.init_state(scene, params, data["position"], 0.5, dtype=F32)
    np.testing.assert_array_equal(back.position, state.position)
    np.testing.assert_array_equal(back.position_residual, state.position_residual)
