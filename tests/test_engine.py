"""Engine mechanics: neighbour lists and history across rebuilds, overflow recovery,
static scene pruning, ensembles, padding, input validation."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem.engine import integrate, neighbors as nb
from jaxdem.engine.rollout import stack_states


def bumpy_chute(skin, n_mobile=4, theta=55.0, g=20.0):
    """Mobile grains (touching, in hollows) driven over a square layer of frozen grains
    by tilted gravity of magnitude g (x, y periodic)."""
    scene = jd.Scene(box=(6.0, 6.0, 6.0), boundary="periodic_xy", skin=skin)
    th = np.radians(theta)
    params = jd.make_params(scene, gravity=(g * np.sin(th), 0.0, -g * np.cos(th)))
    gx, gy = np.meshgrid(np.arange(6) + 0.5, np.arange(6) + 0.5, indexing="ij")
    base = np.stack([gx.ravel(), gy.ravel(), np.full(36, 0.5)], axis=1)
    h = 0.5 + np.sqrt(0.5) + 1e-3  # resting in a hollow of the base
    mobile = np.array([[1.0, 1.0, h], [2.0, 1.0, h], [1.0, 2.0, h], [2.0, 2.0, h]])[:n_mobile]
    x = np.concatenate([base, mobile])
    frozen = np.arange(len(x)) < 36
    return scene, params, jd.init_state(scene, params, x, 0.5, frozen=frozen)


def observe(s):
    return dict(x=s.position, ref=s.neighbor.reference_position, h=jnp.max(jnp.abs(s.history)))


@pytest.mark.slow
def test_history_survives_rebuilds():
    """Skin 0.1 (rebuild every ~50 steps) against rebuild-every-step (skin 0) over
    contacts that persist across many rebuilds: same trajectory to round-off."""
    n = 5000
    sc_a, p_a, s_a = bumpy_chute(0.1)
    sc_b, p_b, s_b = bumpy_chute(0.0)
    fa, oa, _ = jd.run(sc_a, p_a, s_a, n, observe=observe, chunk=1000)
    fb, ob, _ = jd.run(sc_b, p_b, s_b, n, observe=observe, chunk=1000)
    rebuilds = np.sum(np.any(np.diff(np.asarray(oa["ref"]), axis=0) != 0, axis=(1, 2)))
    assert 5 <= rebuilds < n // 20, rebuilds  # the skinned run really rebuilt, but not every step
    assert float(np.max(oa["h"])) > 1e-4  # tangential springs were loaded
    # float64 round-off only (summation order over slots differs): atol 1e-10 d.
    np.testing.assert_allclose(np.asarray(fa.position), np.asarray(fb.position), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(fa.velocity), np.asarray(fb.velocity), rtol=0, atol=1e-8)


@pytest.mark.parametrize("observe_every", [None, pytest.param(1, marks=pytest.mark.slow),
                                           pytest.param(50, marks=pytest.mark.slow)])
def test_run_chunks_equal_the_scan(observe_every):
    """`run`'s chunks (compiled with its chunk compiler options, `rollout._CHUNK_JIT`, and
    split at 2,500 steps) are one scan's steps bit for bit: same rebuilds, history and
    state, with and without observations. Parameters are jit arguments, as in `run`
    (closed over as constants, XLA folds them differently)."""
    sc, p, s = bumpy_chute(0.1)
    kw = dict(observe=None if observe_every is None else observe, observe_every=observe_every or 1)
    fa, oa = jax.jit(lambda p, s: jd.rollout(sc, p, s, 5000, **kw))(p, s)
    fc, oc, _ = jd.run(sc, p, s, 5000, chunk=2500, **kw)
    assert int(fc.step) == 5000
    if oa is not None:  # the run rebuilt several times with loaded springs
        assert np.sum(np.any(np.diff(np.asarray(oa["ref"]), axis=0) != 0, axis=(1, 2))) >= 5
        assert float(np.max(oa["h"])) > 1e-4
    for a, c in zip(jax.tree.leaves((fa, oa)), jax.tree.leaves((fc, oc))):
        assert np.array_equal(np.asarray(a), np.asarray(c))


def history_by_partner(state):
    idx = np.asarray(state.neighbor.idx)
    h = np.asarray(state.history)
    n = idx.shape[0]
    return {(i, int(j)): h[i, k].tobytes() for i in range(n) for k, j in enumerate(idx[i]) if j < n}


def test_rebuild_keeps_bit_identical_history():
    sc, p, s = bumpy_chute(0.1)
    s, _ = jd.rollout(sc, p, s, 1500)
    before = history_by_partner(s)
    # rebuild from a reshuffled list: same partners, different slots
    perm = np.argsort(np.random.default_rng(0).random(s.neighbor.idx.shape), axis=1)
    shuffled = s.replace(neighbor=dataclasses.replace(s.neighbor, idx=jnp.take_along_axis(s.neighbor.idx, perm, 1)),
                         history=jnp.take_along_axis(s.history, perm[..., None], 1))
    rebuilt = integrate.rebuild(sc, shuffled)
    after = history_by_partner(rebuilt)
    assert any(np.frombuffer(v).any() for v in before.values())
    for key, val in before.items():
        if np.frombuffer(val).any():
            assert after[key] == val  # bit-identical


def test_remap_history_new_slots_are_zero():
    old = jnp.array([[1, 2, 4, 4], [0, 2, 3, 4], [0, 1, 4, 4], [1, 4, 4, 4]])
    new = jnp.array([[2, 3, 4], [3, 0, 4], [0, 3, 4], [2, 1, 4]])
    h = jnp.arange(4 * 4 * 3, dtype=float).reshape(4, 4, 3) + 1
    out = np.asarray(nb.remap_history(old, new, h))
    np.testing.assert_array_equal(out[0, 0], h[0, 1])
    np.testing.assert_array_equal(out[0, 1], 0)   # new partner 3
    np.testing.assert_array_equal(out[1, 0], h[1, 2])
    np.testing.assert_array_equal(out[1, 1], h[1, 0])
    np.testing.assert_array_equal(out[:, 2], 0)   # padding
    np.testing.assert_array_equal(out[3, 1], h[3, 0])


def falling_gas(extra_capacity):
    scene = jd.Scene(box=(4.5, 4.5, 12.0), boundary="periodic_xy", walls=(jd.PlaneWall((0, 0, 1)),))
    params = jd.make_params(scene, gravity=(0.0, 0.0, -100.0), dt=5e-5)
    g = (np.arange(3) + 0.5) * 1.5
    x = np.stack(np.meshgrid(g, g, g + 0.2, indexing="ij"), -1).reshape(-1, 3)
    x = x + np.random.default_rng(1).uniform(-0.1, 0.1, x.shape)
    return scene, params, jd.init_state(scene, params, x, 0.5, extra_capacity=extra_capacity)


@pytest.mark.slow
def test_overflow_is_recovered_and_equals_a_big_enough_run():
    sc, p, s_small = falling_gas(extra_capacity=0)
    _, _, s_big = falling_gas(extra_capacity=24)
    assert s_small.neighbor.max_occupancy < s_big.neighbor.max_occupancy
    f_small, _, grown = jd.run(sc, p, s_small, 8000, chunk=1000)
    f_big, _, grown_big = jd.run(sc, p, s_big, 8000, chunk=1000)
    assert grown >= 1 and grown_big == 0
    assert f_small.neighbor.max_occupancy > s_small.neighbor.max_occupancy
    # the pile compacted: grains now have several neighbours
    assert f_small.neighbor.max_occupancy >= 3
    # same physics: round-off only (float64), atol 1e-9 d
    np.testing.assert_allclose(np.asarray(f_small.position), np.asarray(f_big.position), rtol=0, atol=1e-9)


def test_trimmed_list_runs_as_the_untrimmed_and_settle_trims():
    """`rollout.trim_neighbors` gives a list with fewer slots, in the same order, whose
    run is the untrimmed run up to the order XLA sums the shorter rows in (positions,
    velocities, spins and every partner's history within 1e-12 over 1,000 steps in
    float64; measured 0 here for 24 -> 16 slots and 7e-13 d over 6,000 steps for
    24 -> 8), and `settle` returns its pile's list trimmed."""
    from jaxdem.engine.rollout import trim_neighbors
    from jaxdem.scenes.packing import settle
    sc, p, s = falling_gas(extra_capacity=24)
    v = np.random.default_rng(2).normal(0.0, 2.0, s.velocity.shape)  # sideways too: slip, so history
    s = jd.init_state(sc, p, s.position, 0.5, velocity=v, extra_capacity=24)
    s, _, _ = jd.run(sc, p, s, 3000, chunk=1000)  # fallen and packing: contacts with history
    t = trim_neighbors(sc, s)
    n = s.position.shape[0]
    listed = int(np.max(np.sum(np.asarray(s.neighbor.idx) < n, axis=1)))
    assert listed < t.neighbor.max_occupancy < s.neighbor.max_occupancy
    k = t.neighbor.max_occupancy
    assert np.array_equal(np.asarray(s.neighbor.idx)[:, :k], np.asarray(t.neighbor.idx))
    assert np.all(np.asarray(s.neighbor.idx)[:, k:] == n)
    assert np.max(np.abs(np.asarray(s.history))) > 0
    a, _, _ = jd.run(sc, p, s, 1000, chunk=1000)
    b, _, _ = jd.run(sc, p, t, 1000, chunk=1000)
    for key in ("position", "velocity", "angular_velocity"):
        np.testing.assert_allclose(np.asarray(getattr(b, key)), np.asarray(getattr(a, key)), rtol=0, atol=1e-12)
    carried = nb.remap_history(b.neighbor.idx, a.neighbor.idx, b.history)
    np.testing.assert_allclose(np.asarray(carried), np.asarray(a.history), rtol=0, atol=1e-12)
    settled, _, _ = settle(sc, p, falling_gas(extra_capacity=24)[2], 2000)
    assert settled.neighbor.max_occupancy < s.neighbor.max_occupancy
    # a lattice whose cells' order the cell capacity changes (a list allocated afresh,
    # with the measured cell capacity, lists the same partners in another order)
    sc = jd.Scene(box=(4.2, 4.2, 4.2), boundary="periodic")
    g = np.arange(4) * 1.05 + 0.5
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x = x + np.random.default_rng(1).uniform(-0.05, 0.05, x.shape)
    s = jd.init_state(sc, jd.make_params(sc, gravity=(0.0, 0.0, 0.0)), x, 0.5, extra_capacity=24)
    fresh = nb.allocate(sc, s.position, reference=s.neighbor.reference_position)
    t = nb.trim(sc, s.position, s.neighbor)
    k = t.max_occupancy
    assert k < s.neighbor.max_occupancy and t.cell_list_capacity == s.neighbor.cell_list_capacity
    assert not np.array_equal(np.asarray(fresh.idx), np.asarray(s.neighbor.idx)[:, :k])
    assert np.array_equal(np.asarray(t.idx), np.asarray(s.neighbor.idx)[:, :k])


def count_eqns(jaxpr, primitive=None):
    """Equations in a jaxpr and its sub-jaxprs (only those of `primitive` when given)."""
    n = 0
    for eqn in jaxpr.eqns:
        n += primitive is None or eqn.primitive.name == primitive
        for v in eqn.params.values():
            for j in (v if isinstance(v, (tuple, list)) else [v]):
                if hasattr(j, "jaxpr") and hasattr(j.jaxpr, "eqns"):
                    n += count_eqns(j.jaxpr, primitive)
                elif hasattr(j, "eqns"):
                    n += count_eqns(j, primitive)
    return n


def _step_size(scene):
    params = jd.make_params(scene)
    x = np.stack(np.meshgrid(*[np.arange(4) * 1.05 + 0.6] * 3, indexing="ij"), -1).reshape(-1, 3)
    s = jd.init_state(scene, params, x, 0.5)
    # the force/kick phase (the neighbour-list phase is the same for every scene)
    jaxpr = jax.make_jaxpr(lambda p, st: integrate.kick(scene, p, st))(params, s)
    return s, count_eqns(jaxpr.jaxpr)


def test_frictionless_scene_has_no_tangential_state_or_code():
    base = dict(box=(5.0, 5.0, 5.0), boundary="periodic")
    s_fric, n_fric = _step_size(jd.Scene(**base, friction=True))
    s_free, n_free = _step_size(jd.Scene(**base, friction=False))
    assert s_fric.history is not None and s_fric.angular_velocity is not None
    assert s_free.history is None and s_free.angular_velocity is None and s_free.torque is None
    leaves_f = len(jax.tree.leaves(s_fric))
    leaves_0 = len(jax.tree.leaves(s_free))
    assert leaves_0 <= leaves_f - 4  # history, angular velocity, torque, torque_prev gone
    assert n_free < 0.75 * n_fric, (n_free, n_fric)
    p = jd.make_params(jd.Scene(**base, friction=False))
    assert p.tangential is None


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["extrapolated", "lammps"])
def test_scene_without_tangential_dashpot_drops_its_code_not_its_physics(integrator):
    """tangential_damping=False: no gamma_t leaf, no extrapolated spin state, fewer ops,
    and the same trajectory as the full law with gamma_t = 0 (sliding and rolling grains
    on a bumpy frozen base and a wall), to round-off."""
    def run(damping):
        scene = jd.Scene(box=(6.0, 6.0, 6.0), boundary="periodic_xy", integrator=integrator,
                         tangential_damping=damping, walls=(jd.PlaneWall(),))
        th = np.radians(60.0)
        params = jd.make_params(scene, gravity=(20 * np.sin(th), 0.0, -20 * np.cos(th)))
        gx, gy = np.meshgrid(np.arange(6) + 0.5, np.arange(3) + 0.5, indexing="ij")
        base = np.stack([gx.ravel(), gy.ravel(), np.full(18, 0.5)], axis=1)  # y < 3; the wall z = 0 beyond
        h = 0.5 + np.sqrt(0.5) + 1e-3
        x = np.concatenate([base, [[1.0, 1.0, h], [2.0, 1.0, h], [1.0, 2.0, h + 0.3], [1.0, 4.5, 0.4999]]])
        state = jd.init_state(scene, params, x, 0.5, frozen=np.arange(len(x)) < 18)
        final, load = jd.rollout(scene, params, state, 3000, observe=lambda s: (
            jnp.abs(s.history).max(), 0.0 if s.wall_history is None else jnp.abs(s.wall_history).max()))
        n_ops = count_eqns(jax.make_jaxpr(lambda p, st: integrate.kick(scene, p, st))(params, final).jaxpr)
        return params, final, n_ops

    p_full, s_full, n_full = run(True)
    p_lean, s_lean, n_lean = run(False)
    assert p_full.tangential.gamma_t is not None and p_lean.tangential.gamma_t is None
    if integrator == "extrapolated":
        assert s_full.torque_prev is not None and s_lean.torque_prev is None
    assert n_lean < n_full, (n_lean, n_full)
    # grain-grain and grain-wall contacts stuck and slipped; every grain moved
    assert float(jnp.abs(s_full.history).max()) > 1e-6 and float(jnp.abs(s_full.wall_history).max()) > 1e-6
    assert float(jnp.abs(s_full.velocity[18:, 0]).min()) > 0.1
    for name in ("position", "velocity", "angular_velocity", "history", "wall_history"):
        np.testing.assert_allclose(np.asarray(getattr(s_lean, name)), np.asarray(getattr(s_full, name)),
                                   rtol=1e-9, atol=1e-10, err_msg=name)
    with pytest.raises(ValueError, match="gamma_t"):
        jd.make_params(jd.Scene(tangential_damping=False), gamma_t=1.0)


def test_scene_without_walls_has_no_wall_code():
    base = dict(box=(5.0, 5.0, 5.0), boundary="periodic_xy")
    s_w, n_w = _step_size(jd.Scene(**base, walls=(jd.PlaneWall(),)))
    s_0, n_0 = _step_size(jd.Scene(**base))
    assert s_0.wall_history is None and s_w.wall_history is not None
    assert n_0 < n_w


@pytest.mark.slow
@pytest.mark.parametrize("frozen_base", [True, False])
def test_monodisperse_scene_drops_partner_gathers_not_physics(frozen_base):
    """Scene(monodisperse=True) (and frozen_grains=False without a frozen base): fewer
    gathers in the force phase and the same trajectory, bit for bit, as the general
    scene: grains sliding and rolling over a frozen bumpy base, or colliding on a wall."""
    rng = np.random.default_rng(7)
    if frozen_base:
        def build(**flags):
            scene, params, state = bumpy_chute(0.1)
            scene = scene.replace(**flags)
            return scene, params, jd.init_state(scene, params, state.position, 0.5, frozen=state.frozen)
        lean = dict(monodisperse=True)
    else:
        x = np.stack(np.meshgrid(*[np.arange(4) * 1.1 + 0.55] * 2, [0.55, 1.65, 2.75], indexing="ij"),
                     -1).reshape(-1, 3)
        v = 2.0 * rng.normal(size=x.shape)

        def build(**flags):
            scene = jd.Scene(box=(4.4, 4.4, 8.0), boundary="periodic_xy", walls=(jd.PlaneWall(),), **flags)
            params = jd.make_params(scene, gravity=(5.0, 0.0, -10.0))
            return scene, params, jd.init_state(scene, params, x, 0.5, velocity=v)
        lean = dict(monodisperse=True, frozen_grains=False)
    out = {}
    for name, flags in (("general", {}), ("lean", lean)):
        scene, params, state = build(**flags)
        final, load = jd.rollout(scene, params, state, 3000, observe=lambda s: (
            jnp.abs(s.history).max(), 0.0 if s.wall_history is None else jnp.abs(s.wall_history).max()))
        gathers = count_eqns(jax.make_jaxpr(lambda p, st: integrate.kick(scene, p, st))(params, final).jaxpr,
                             "gather")
        out[name] = (final, gathers, load)
    (s_gen, g_gen, load), (s_lean, g_lean, _) = out["general"], out["lean"]
    assert g_lean == g_gen - (1 if frozen_base else 2), (g_lean, g_gen)
    # grain-grain (and grain-wall) tangential springs were loaded; grains spun
    assert float(jnp.max(load[0])) > 1e-4 and (frozen_base or float(jnp.max(load[1])) > 1e-4)
    assert float(jnp.abs(s_gen.angular_velocity).max()) > 0.1
    names = ("position", "velocity", "angular_velocity", "history") + (() if frozen_base else ("wall_history",))
    for name in names:
        np.testing.assert_array_equal(np.asarray(getattr(s_lean, name)), np.asarray(getattr(s_gen, name)),
                                      err_msg=name)


def test_scene_grain_promises_are_checked():
    x = np.array([[1.0, 1.0, 1.0], [2.5, 1.0, 1.0]])
    scene = jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", neighbor_method="all_pairs", monodisperse=True,
                     frozen_grains=False)
    params = jd.make_params(scene)
    with pytest.raises(ValueError, match="radius: .*monodisperse"):
        jd.init_state(scene, params, x, np.array([0.5, 0.4]))
    with pytest.raises(ValueError, match="mass: .*monodisperse"):
        jd.init_state(scene, params, x, 0.5, mass=np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="frozen: .*frozen_grains"):
        jd.init_state(scene, params, x, 0.5, frozen=np.array([True, False]))
    jd.init_state(scene.replace(frozen_grains=True), params, x, 0.5, mass=np.array([2.0, 1.0]),
                  frozen=np.array([True, False]))  # a frozen grain's mass is not used


@pytest.mark.slow
def test_cell_list_forces_equal_all_pairs():
    rng = np.random.default_rng(3)
    g = np.arange(5) * 1.0 + 0.5
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + rng.uniform(-0.02, 0.02, (125, 3))
    v = rng.normal(size=x.shape)
    out = []
    for method in ("cell", "all_pairs"):
        sc = jd.Scene(box=(5.0, 5.0, 5.0), boundary="periodic", neighbor_method=method)
        p = jd.make_params(sc, gravity=(0, 0, 0))
        s = jd.init_state(sc, p, x, 0.5, velocity=v)
        s, _ = jd.rollout(sc, p, s, 50)
        out.append(s)
    assert float(jnp.max(jnp.abs(out[0].force))) > 1.0
    np.testing.assert_allclose(np.asarray(out[0].force), np.asarray(out[1].force), atol=1e-8)


@pytest.mark.parametrize("boundary", ["periodic", "periodic_xy", "free"])
def test_list_rebuild_equals_jax_md_update(boundary):
    """`neighbors.update` gives jax-md's Dense list (slot order included) and its
    overflow bits, also when the neighbour or the cell capacity is too small."""
    rng = np.random.default_rng(4)
    box = (6.0, 5.0, 7.0)
    x = rng.uniform(0.0, 1.0, (300, 3)) * np.asarray(box)  # dense enough: ~7 partners within 1.1
    sc = jd.Scene(box=box, boundary=boundary)
    nbrs = nb.allocate(sc, jnp.asarray(x))
    moved = jnp.asarray(x + rng.normal(0.0, 0.1, x.shape))
    if boundary == "periodic":
        moved = jnp.mod(moved, jnp.asarray(box))
    pec = nb.partition.PEC
    for case, bits in ((nbrs, 0), (dataclasses.replace(nbrs, max_occupancy=3, idx=nbrs.idx[:, :3]),
                                   int(pec.NEIGHBOR_LIST_OVERFLOW)),
                       (dataclasses.replace(nbrs, cell_list_capacity=2), int(pec.CELL_LIST_OVERFLOW))):
        ours, ref = jax.jit(lambda p, c=case: nb.update(sc, c, p))(moved), case.update(moved)
        assert np.array_equal(np.asarray(ours.idx), np.asarray(ref.idx))
        assert int(ours.error.code) == int(ref.error.code) and int(ours.error.code) & bits == bits
        assert np.array_equal(np.asarray(ours.reference_position), np.asarray(moved))
    assert int(nb.update(sc, nbrs, moved).error.code) == 0 and np.sum(np.asarray(nbrs.idx) < 300) > 300


@pytest.mark.parametrize("method", ["all_pairs", "cell"])
def test_neighbor_lists_scatter_no_int64_into_int32(method):
    """Under x64 no list build or rebuild casts int64 ids into the int32 list (JAX's
    FutureWarning "scatter inputs have incompatible types", an error in later JAX); and
    the ids are int32. N = 29 and 31: shapes no other test compiles (warnings are raised
    while tracing)."""
    import warnings
    rng = np.random.default_rng(6)
    n = 29 if method == "all_pairs" else 31
    sc = jd.Scene(box=(6.0, 6.0, 6.0), boundary="periodic", neighbor_method=method)
    x = jnp.asarray(rng.uniform(0.0, 6.0, (n, 3)))
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)
        nbrs = nb.allocate(sc, x)
        moved = nb.update(sc, nbrs, jnp.mod(x + 0.05, 6.0))
    assert nbrs.idx.dtype == moved.idx.dtype == jnp.int32


def brute_force_hooke(x, v, radius, box, k_n, gamma_n):
    """Independent O(N^2) numpy frictionless Hookean forces, fully periodic box."""
    n = len(x)
    f = np.zeros_like(x)
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            d = x[i] - x[j]
            d -= box * np.round(d / box)
            r = np.linalg.norm(d)
            delta = radius[i] + radius[j] - r
            if delta > 0:
                nrm = d / r
                m_eff = 0.5
                f[i] += (k_n * delta - gamma_n * m_eff * np.dot(v[i] - v[j], nrm)) * nrm
    return f


def test_forces_against_independent_brute_force():
    rng = np.random.default_rng(5)
    g = np.arange(4) * 0.99 + 0.5
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + rng.uniform(-0.01, 0.01, (64, 3))
    v = rng.normal(size=x.shape)
    box = np.array([3.96, 3.96, 3.96])
    sc = jd.Scene(box=tuple(box), boundary="periodic", friction=False, neighbor_method="all_pairs")
    p = jd.make_params(sc, gravity=(0, 0, 0))
    s = jd.init_state(sc, p, x, 0.5, velocity=v)
    expected = brute_force_hooke(np.asarray(s.position), v, np.full(64, 0.5), box, 2e5, 50.0)
    assert np.abs(expected).max() > 100
    np.testing.assert_allclose(np.asarray(s.force), expected, atol=1e-8)  # float64


def test_padding_slots_carry_no_force_history_or_gradient():
    sc, p, s = bumpy_chute(0.1)
    s, _ = jd.rollout(sc, p, s, 200)
    idx = np.asarray(s.neighbor.idx)
    pad = idx == idx.shape[0]
    assert pad.any()
    np.testing.assert_array_equal(np.asarray(s.history)[pad], 0.0)

    def energy_like(pos):
        st = s.replace(position=pos)
        return jnp.sum(integrate.kick(sc, p, st).force ** 2)

    g = jax.grad(energy_like)(s.position)
    assert np.all(np.isfinite(np.asarray(g)))
    # a base grain far from the mobile ones gets no more gradient than the grains in contact
    far = np.asarray(g)[20]
    assert np.all(far == 0.0) or np.linalg.norm(far) < np.linalg.norm(np.asarray(g)).max()


@pytest.mark.slow
def test_ensemble_matches_sequential_runs():
    members = [bumpy_chute(0.1, theta=th) for th in (50.0, 55.0, 60.0)]
    sc = members[0][0]
    seq = [jd.run(sc, p, s, 1500, chunk=500, observe=lambda st: st.neighbor.reference_position)
           for _, p, s in members]
    params = jax.tree.map(lambda *a: jnp.stack(a), *[m[1] for m in members])
    state = stack_states(sc, [m[2] for m in members])
    fin, obs, _ = jd.run(sc, params, state, 1500, chunk=500, ensemble=True,
                         observe=lambda st: st.neighbor.reference_position)
    for b, (f, o, _) in enumerate(seq):
        # rebuilt on exactly the same steps as alone
        alone = np.any(np.diff(np.asarray(o), axis=0) != 0, axis=(1, 2))
        batched = np.any(np.diff(np.asarray(obs[:, b]), axis=0) != 0, axis=(1, 2))
        np.testing.assert_array_equal(alone, batched)
        # float64 round-off only: atol 1e-11 d
        np.testing.assert_allclose(np.asarray(fin.position[b]), np.asarray(f.position), rtol=0, atol=1e-11)
    # members differ (the sweep is not trivially the same run three times)
    assert float(jnp.max(jnp.abs(fin.position[0] - fin.position[2]))) > 1e-3


@pytest.mark.slow
def test_checkpointed_rollout_same_gradient():
    sc, p, s = bumpy_chute(0.1, n_mobile=2)

    def loss(k_n, ckpt):
        pp = p.replace(normal=p.normal.__class__(k_n, p.normal.gamma_n))
        fin, _ = jd.rollout(sc, pp, s, 100, checkpoint=ckpt)
        return jnp.sum(fin.position[36:, 0])

    g0 = jax.grad(loss)(p.normal.k_n, False)
    g1 = jax.grad(loss)(p.normal.k_n, True)
    assert np.isfinite(g0) and g0 != 0
    np.testing.assert_allclose(g1, g0, rtol=1e-12)


def test_float32_when_x64_requested_off():
    sc, p, s = bumpy_chute(0.1, n_mobile=1)
    p32 = jd.make_params(sc, dtype=jnp.float32)
    assert p32.normal.k_n.dtype == jnp.float32
    assert s.position.dtype == jnp.float64


# ---------------------------------------------------------------- bad input
def _two(scene=None, **kw):
    scene = scene or jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", neighbor_method="all_pairs")
    args = dict(position=np.array([[1.0, 1.0, 1.0], [2.5, 1.0, 1.0]]), radius=0.5)
    pkw = {k: kw.pop(k) for k in list(kw) if k in ("k_n", "gamma_n", "k_t", "gamma_t", "mu", "dt")}
    args.update(kw)
    return jd.init_state(scene, jd.make_params(scene, **pkw), **args)


@pytest.mark.parametrize("kw, name", [
    (dict(k_n=0.0), "k_n"), (dict(k_n=-1.0), "k_n"), (dict(k_n=float("nan")), "k_n"),
    (dict(gamma_n=-1.0), "gamma_n"), (dict(mu=-0.1), "mu"), (dict(k_t=-1.0), "k_t"),
    (dict(gamma_t=-1.0), "gamma_t"), (dict(dt=0.0), "dt"), (dict(dt=2e-3), "dt"),
    (dict(radius=0.0), "radius"), (dict(radius=-0.5), "radius"), (dict(radius=0.7), "radius"),
    (dict(mass=np.array([1.0, 0.0])), "mass"),
    (dict(position=np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])), "position"),
    (dict(position=np.array([[1.0, 1.0, 1.0], [1.5, 1.0, 1.0]])), "overlap"),
    (dict(position=np.array([[1.0, np.nan, 1.0], [2.5, 1.0, 1.0]])), "position"),
    (dict(velocity=np.array([[np.inf, 0, 0], [0, 0, 0]])), "velocity"),
])
def test_bad_input_raises_naming_the_argument(kw, name):
    with pytest.raises(ValueError, match=name):
        _two(**kw)


def test_material_is_checked_in_a_frictionless_scene_too():
    """A frictionless scene drops mu, k_t and gamma_t, but bad values are still refused
    (they used to pass unchecked)."""
    sc = jd.Scene(friction=False)
    for kw, name in ((dict(mu=-1.0), "mu"), (dict(mu=float("nan")), "mu"), (dict(k_t=-1.0), "k_t"),
                     (dict(gamma_t=-2.0), "gamma_t")):
        with pytest.raises(ValueError, match=f"{name} must be"):
            jd.make_params(sc, **kw)
    assert jd.make_params(sc, mu=0.0).tangential is None


def test_bad_scene_raises():
    with pytest.raises(ValueError, match="boundary"):
        jd.Scene(boundary="helical")
    with pytest.raises(ValueError, match="normal"):
        jd.Scene(normal="linear")
    with pytest.raises(ValueError, match="box"):
        jd.Scene(box=(1.0, 1.0, -1.0))
    with pytest.raises(ValueError, match="3 x cutoff"):
        _two(jd.Scene(box=(2.0, 10.0, 10.0), boundary="free"))


def test_dt_warning_and_force():
    with pytest.warns(UserWarning, match="t_c/20"):
        _two(dt=4e-4)
    with pytest.warns(UserWarning, match="t_c/20"):  # forced past t_c/5: built, and still warned
        s = _two(dt=2e-3, force_dt=True)
    assert s.position.shape == (2, 3)


def test_stack_states_gives_every_member_the_room_its_rebuilt_list_needs(monkeypatch):
    """Member A's list is full (no spare slot), B's has one more slot than A needs but B
    needs fewer: rebuilt with the allocation's spare slots, A needs more than either had.
    The batch gets A's need for both (it used to give them different capacities, and the
    stack failed), and each member keeps its own pairs. Slot counts at unit granularity
    (`SLOT_MULTIPLE` 1), so that one slot more or less is a different capacity."""
    monkeypatch.setattr(nb, "SLOT_MULTIPLE", 1)
    sc, p, a = bumpy_chute(0.1)
    lifted = np.asarray(a.position).copy()
    lifted[36:, 2] += 3.0  # B: the same grains, the mobile ones clear of the base
    b = jd.init_state(sc, p, lifted, 0.5, frozen=np.asarray(a.frozen))
    need_a = nb.allocate(sc, a.position, extra_capacity=0).max_occupancy
    need_b = nb.allocate(sc, b.position, extra_capacity=0).max_occupancy
    assert need_b + 2 <= need_a + 1  # B's rebuilt list fits in what it has, A's does not
    def relisted(s, new):  # the history carried by partner id, as the engine does
        hist = None if s.history is None else nb.remap_history(s.neighbor.idx, new.idx, s.history)
        return s.replace(neighbor=new, history=hist)

    a = relisted(a, nb.allocate(sc, a.position, extra_capacity=0))
    b = relisted(b, nb.allocate(sc, b.position, extra_capacity=0, min_capacity=need_a + 1))
    batch = stack_states(sc, [a, b])
    assert batch.neighbor.max_occupancy == need_a + 2
    for k, s in enumerate((a, b)):
        n = s.position.shape[0]
        pairs = lambda idx: {(i, int(j)) for i, row in enumerate(np.asarray(idx)) for j in row if j < n}
        assert pairs(batch.neighbor.idx[k]) == pairs(s.neighbor.idx)
