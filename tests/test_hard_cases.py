"""Hard-case stability suite (issue #4): stiff, overdamped, elastic, fast, grazing,
touching, jammed, polydisperse and long differentiated runs.

PHYSICS.md units: d = 1 (largest diameter), m = 1 (unit-diameter grain), g = 1,
tau = sqrt(d/g); float64 (tests/conftest.py). Every case checks that it ran to completion
with finite positions, velocities and forces (and gradients where differentiated), that
no grain was lost (count unchanged, inside the box along free axes, none below a floor
wall), that no contact was silently dropped (the neighbour list's error code is clean
after the run, regrowths are counted, and every touching pair found by brute force is in
the list), and asserts a physically sane outcome with its tolerance in a comment.

Hookean closed form (m_eff = m_i m_j/(m_i + m_j), 1/2 for two unit grains, m for a wall):
    w = sqrt(k_n/m_eff - gamma_n^2/4),  t_c = pi/w,  e_n = exp(-gamma_n t_c/2).
gamma_n proportional to sqrt(k_n) keeps e_n fixed (50 at k_n = 2e5: e_n = 0.883).

The chute above theta_max belongs to the chute scene (jaxdem/scenes/chute.py, tests/test_chute.py).
"""
import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import analysis as A
from jaxdem import validate as V
from jaxdem.scenes.collision import Collision, collision_setup, measure

K_REF, GAMMA_REF = 2e5, 50.0  # Silbert (2001) reference grain, e_n = 0.883
GAMMA_026 = 498.5             # e_n = 0.26 at k_n = 2e5 (the talk's most dissipative grain)


def hooke_closed_form(k_n, gamma_n, m_eff=0.5):
    w = math.sqrt(k_n / m_eff - gamma_n ** 2 / 4.0)
    t_c = math.pi / w
    return t_c, math.exp(-gamma_n * t_c / 2.0)


def hooke_max_overlap(k_n, gamma_n, v, m_eff=0.5):
    """Peak overlap of a damped Hookean impact at speed v: delta(t) = (v/w) e^(-gamma t/2)
    sin(w t), maximal where tan(w t) = 2 w / gamma."""
    w = math.sqrt(k_n / m_eff - gamma_n ** 2 / 4.0)
    t = math.atan2(2.0 * w, gamma_n) / w
    return v / w * math.exp(-gamma_n * t / 2.0) * math.sin(w * t)


def scaled_gamma(k_n, gamma_at_ref=GAMMA_REF):
    """gamma_n giving the same e_n at k_n as gamma_at_ref at k_n = 2e5."""
    return gamma_at_ref * math.sqrt(k_n / K_REF)


def all_finite(tree):
    return all(bool(np.all(np.isfinite(np.asarray(a)))) for a in jax.tree.leaves(tree))


def min_image(d, scene):
    d = np.array(d, dtype=float)
    for a, periodic in enumerate(scene.periodic):
        if periodic:
            d[..., a] -= scene.box[a] * np.round(d[..., a] / scene.box[a])
    return d


def pair_overlaps(scene, state):
    """Brute force over all pairs: (i, j, overlap / (R_i + R_j)) for the touching ones."""
    x, r = np.asarray(state.position), np.asarray(state.radius)
    d = min_image(x[:, None, :] - x[None, :, :], scene)
    dist = np.sqrt((d ** 2).sum(-1))
    rsum = r[:, None] + r[None, :]
    np.fill_diagonal(dist, np.inf)
    i, j = np.nonzero(dist < rsum)
    return i, j, (rsum - dist)[i, j] / rsum[i, j]


def check_state(scene, state, n_grains, floor=None, box=True):
    """Finite, nothing lost, neighbour list clean and complete; returns the largest
    relative pair overlap and the largest wall overlap (d). `box=False`: the free-boundary
    collision scenes start at the origin (all_pairs: the box is not used)."""
    assert state.position.shape[0] == n_grains
    for name in ("position", "velocity", "angular_velocity", "force", "torque", "history", "wall_history"):
        value = getattr(state, name)
        assert value is None or all_finite(value), name
    x = np.asarray(state.position)
    for a, periodic in enumerate(scene.periodic):
        if periodic:
            assert np.all((x[:, a] >= 0.0) & (x[:, a] < scene.box[a])), a  # wrapped
        elif box:
            assert np.all((x[:, a] > 0.0) & (x[:, a] < scene.box[a])), a  # none escaped
    wall_overlap = 0.0
    if floor is not None:
        wall_overlap = float(np.max(np.asarray(state.radius) - x[:, 2]))
    if state.neighbor is not None:
        assert int(state.neighbor.error.code) == 0
        i, j, rel = pair_overlaps(scene, state)
        idx = np.asarray(state.neighbor.idx)
        # every touching pair is in the list (no silently dropped contact)
        assert all(jj in idx[ii] for ii, jj in zip(i, j)), "touching pair missing from the neighbour list"
        return (float(rel.max()) if rel.size else 0.0), wall_overlap
    return 0.0, wall_overlap


def random_column(rng, n, lxy, radius, height, z0=0.0, gap=0.02):
    """Non-overlapping centres (gap d between surfaces) in an x,y-periodic column with
    every grain above the floor z = z0 (rejection sampling, largest grains first)."""
    order = np.argsort(-radius)
    pts = np.zeros((n, 3))
    for k, i in enumerate(order):
        while True:
            p = np.array([rng.uniform(0, lxy), rng.uniform(0, lxy), rng.uniform(z0 + radius[i] + gap, z0 + height)])
            d = p - pts[order[:k]]
            d[:, :2] -= lxy * np.round(d[:, :2] / lxy)
            if k == 0 or np.all((d ** 2).sum(-1) > (radius[i] + radius[order[:k]] + gap) ** 2):
                pts[i] = p
                break
    return pts


def ke_per_grain(s):
    """Mean translational kinetic energy per grain (mg d)."""
    return jnp.mean(0.5 * s.mass * jnp.sum(s.velocity ** 2, -1))


# ==================================================================== binary collisions
# Module-level jitted runners with static scenes: cases with the same scene and step
# count share one compilation (compiles dominate the binary-collision cases).
@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _rollout(scene, n_steps, observe, params, state):
    return jd.rollout(scene, params, state, n_steps, observe=observe)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _measure(scene, n_steps, wall, params, state):
    return measure(Collision(scene, params, state, n_steps, wall), params, state)


def rollout_collision(col, observe=None):
    """Runs the collision of `col` and observes every step (jitted)."""
    return _rollout(col.scene, col.n_steps, observe, col.params, col.state)


def measure_collision(col):
    """`collision.measure` of `col` as plain floats."""
    return {k: float(v) for k, v in _measure(col.scene, col.n_steps, col.wall, col.params, col.state).items()}


def pair_normal_force(s):
    """Force on sphere 0 along the unit normal from sphere 1 to sphere 0 (+ = repulsive),
    and the overlap (no gravity in collision scenes)."""
    d = s.position[0] - s.position[1]
    dist = jnp.sqrt(jnp.sum(d * d))
    return jnp.dot(s.force[0], d / dist), s.radius[0] + s.radius[1] - dist


def clamped_overdamped_restitution(k_n, gamma_n, m_eff=0.5):
    """e_n of an overdamped Hookean impact with F_n clamped >= 0 (exact): the overlap
    delta(t) = v (e^(l1 t) - e^(l2 t)) / (l1 - l2) with l1,2 = -gamma/2 +- sqrt(gamma^2/4 -
    k/m); the grains part when F_n = m (k/m delta + gamma delta') reaches 0 (with delta > 0)
    and fly off at -delta'(t*) / v."""
    w2 = k_n / m_eff
    s = math.sqrt(gamma_n ** 2 / 4.0 - w2)
    l1, l2 = -gamma_n / 2.0 + s, -gamma_n / 2.0 - s
    ddelta = lambda t: (l1 * math.exp(l1 * t) - l2 * math.exp(l2 * t)) / (l1 - l2)
    force = lambda t: w2 * (math.exp(l1 * t) - math.exp(l2 * t)) / (l1 - l2) + gamma_n * ddelta(t)
    lo, hi = 0.0, 1.0 / abs(l1)
    while force(hi) > 0:
        hi *= 2.0
    for _ in range(200):  # bisection on the first zero of F_n
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if force(mid) > 0 else (lo, mid)
    return -ddelta(lo)


OVERDAMPED_GAMMA = 5000.0  # gamma^2/4 = 6.25e6 > k_n/m_eff = 4e5 at k_n = 2e5


@pytest.mark.parametrize("limit_damping", [True, False])
def test_overdamped_head_on(limit_damping):
    """gamma_n^2/4 > k_n/m_eff: dt resolves the dashpot (gamma_n dt = pi/50, the
    validator's accurate range), head-on at v = 1."""
    k_n, gamma_n = K_REF, OVERDAMPED_GAMMA
    assert gamma_n ** 2 / 4 > k_n / 0.5
    dt = math.pi / gamma_n / 50
    col = collision_setup(k_n=k_n, gamma_n=gamma_n, mu=0.0, dt=dt, limit_damping=limit_damping)
    final, (f_n, overlap) = rollout_collision(col, pair_normal_force)
    out = measure_collision(col)
    assert all_finite((final.position, final.velocity, final.force, f_n, overlap))
    f_n, overlap = np.asarray(f_n), np.asarray(overlap)
    touching = overlap > 0
    assert touching.any()
    e_n = float(out["e_n"])
    if limit_damping:
        # clamped: never attractive, not even by round-off (the clamp is exact)
        assert f_n.min() >= 0.0, f_n.min()
        # the clamped law parts the grains at F_n = 0 with a small rebound: e_n equals the
        # exact solution of the clamped ODE to 1e-3 relative (measured 4e-5)
        e_exact = clamped_overdamped_restitution(k_n, gamma_n)
        assert e_exact < 0.02 and abs(e_n / e_exact - 1.0) <= 1e-3, (e_n, e_exact)
        assert bool(out["separated"])
    else:
        # LAMMPS default: the dashpot pulls while the overlap creeps back to zero, the
        # grains never rebound: e_n < 1e-4 (measured 5e-6)
        assert abs(e_n) < 1e-4, e_n
        assert f_n[touching].min() < 0.0  # documented: attraction without the clamp
    # peak overlap below the undamped one (v sqrt(m_eff/k_n) = 1.6e-3 d)
    assert overlap.max() < math.sqrt(0.5 / k_n)
    if limit_damping:
        # differentiable through the clamp (jnp.maximum kink): finite gradients
        grad = jax.jit(jax.grad(lambda p: measure(col, p)["e_n"]))(col.params)
        assert all_finite((grad.normal.k_n, grad.normal.gamma_n)), grad.normal


@pytest.mark.parametrize("gamma_n, dt", [
    (OVERDAMPED_GAMMA, math.pi / math.sqrt(K_REF / 0.5) / 50),  # undamped t_c/50: gamma_n dt = 0.5
    (1264.0, hooke_closed_form(K_REF, 1264.0)[0] / 50),        # just below critical: t_c = 0.13 tau
    (1e5, math.pi / math.sqrt(K_REF / 0.5) / 50),              # gamma_n dt = 10
])
def test_unresolved_dashpot_is_refused(gamma_n, dt):
    """The t_c rule alone accepted these (t_c is the undamped value above critical
    damping and diverges at it); each gave a wrong or energy-gaining collision
    (gamma_n dt = 0.5: e_n = 0.066 for an exact 0.0144; gamma_n dt = 10: e_n = 8.9 with
    the clamp). The validator now bounds gamma_n dt (validate.DASHPOT_LIMIT)."""
    with pytest.raises(ValueError, match="gamma_n dt"):
        collision_setup(k_n=K_REF, gamma_n=gamma_n, mu=0.0, dt=dt, limit_damping=True)


@pytest.mark.slow
def test_dashpot_onset_in_packing_at_rest():
    """Why the bound is a third of the single-contact limit (0.5 for the default
    integrator): several contacts per grain add their rates, and a packing at rest
    self-excites from gamma_n dt ~ 0.2 (measured: this two-layer crystal and a settled
    100-grain random pile are stable at 0.16 and heat up at 0.2; k_n = 2e5, gamma_n =
    1000, still underdamped). dt = 4e-4 < t_c/20 (gamma_n dt = 0.4) passed the t_c rule
    silently and heats the pile to KE ~ 1e-2 mg d per grain."""
    lxy = 4.0
    scene = jd.Scene(box=(lxy, lxy, 6.0), boundary="periodic_xy", friction=False, walls=(jd.PlaneWall(),))
    g = np.arange(4) + 0.5
    x = np.stack(np.meshgrid(g, g, [0.5, 0.5 + np.sqrt(0.5) + 1e-6], indexing="ij"), -1).reshape(-1, 3)
    x[x[:, 2] > 1, :2] += 0.5  # second layer in the hollows of a touching square layer
    n = len(x)
    gamma_n = 1000.0
    t_c = hooke_closed_form(K_REF, gamma_n)[0]
    runs = {}
    for g_dt in (0.1, 0.4):
        params = jd.make_params(scene, gamma_n=gamma_n, dt=g_dt / gamma_n)
        assert params.dt <= t_c / 20  # the t_c rule alone does not even warn
        if g_dt > V.MAX_DASHPOT_FRACTION * V.DASHPOT_LIMIT["extrapolated"]:
            with pytest.raises(ValueError, match="gamma_n dt"):
                jd.init_state(scene, params, x, 0.5)
            with pytest.warns(UserWarning, match="gamma_n dt"):
                state = jd.init_state(scene, params, x, 0.5, force_dt=True)
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("error", UserWarning)  # accepted without a warning
                state = jd.init_state(scene, params, x, 0.5)
        final, ke, _ = jd.run(scene, params, state, 4000, observe=ke_per_grain, chunk=4000)
        runs[g_dt] = (final, np.asarray(ke))
    final, ke = runs[0.1]
    check_state(scene, final, n, floor=True)
    # accepted step: the landing transient decays to round-off (KE per grain < 1e-20 mg d
    # at the end; measured 4e-27)
    assert ke[-1] < 1e-20, ke[-1]
    # the refused step, forced: the pile at rest heats up (documents what the refusal
    # prevents: KE per grain > 1e-4 mg d at the end, measured 4e-2)
    final, ke = runs[0.4]
    assert all_finite((final.position, final.velocity)) and ke[-1] > 1e-4, ke[-1]


def test_elastic_head_on_restitution_is_one():
    """gamma_n = 0, two unit grains and a grain on the wall, dt = t_c/50."""
    for wall, m_eff in ((False, 0.5), (True, 1.0)):
        t_c, _ = hooke_closed_form(K_REF, 0.0, m_eff)
        col = collision_setup(k_n=K_REF, gamma_n=0.0, mu=0.0, dt=t_c / 50, wall=wall)
        out = measure_collision(col)
        assert all(math.isfinite(out[k]) for k in ("e_n", "t_c", "max_overlap"))
        # e_n = 1 within 1e-6 (closed form exact; measured 1.3e-7: velocity Verlet's phase
        # error only) and t_c within 1e-3 (the collision tolerance of tests/test_collision.py)
        assert abs(out["e_n"] - 1.0) <= 1e-6, out
        assert abs(out["t_c"] / t_c - 1.0) <= 1e-3, out


def _wall_frame(s):
    return s.force[0], s.angular_velocity[0], s.position[0, 2] < s.radius[0]


def _wall_oblique(mu, v_t):
    """Elastic sphere (m = 1) on the wall z = 0 with friction code on, v_n = 1."""
    t_c = math.pi / math.sqrt(K_REF)
    col = collision_setup(k_n=K_REF, gamma_n=0.0, k_t=2.0 / 7.0 * K_REF, gamma_t=0.0, mu=mu,
                          v_normal=1.0, v_tangential=v_t, wall=True, friction=True, dt=t_c / 200)
    assert col.scene.friction and col.scene.rotation

    final, (force, spin, touching) = rollout_collision(col, _wall_frame)
    out = measure_collision(col)
    assert all_finite((final.position, final.velocity, final.angular_velocity, force, spin, final.wall_history))
    return col, final, np.asarray(force), np.asarray(touching), out


def test_elastic_oblique_frictionless_keeps_tangential_velocity():
    """mu = 0 with the tangential code compiled in (cap 0, spring truncated to zero)."""
    v_t = 2.0
    col, final, force, touching, out = _wall_oblique(0.0, v_t)
    assert touching.any()
    # no tangential force at all: tangential velocity and spin unchanged to round-off (1e-12)
    assert np.abs(force[:, :2]).max() <= 1e-12
    np.testing.assert_allclose(np.asarray(final.velocity[0, :2]), [v_t, 0.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(final.angular_velocity[0]), 0.0, rtol=0, atol=1e-12)
    # elastic: e_n = 1 within 1e-3 (dt = t_c/200)
    assert abs(out["e_n"] - 1.0) <= 1e-3, out


def test_elastic_oblique_mu_ten_sticks():
    """mu = 10, v_t/v_n = 2: |F_t|/|F_n| stays at (2/7) v_t/v_n = 0.57 << mu, the contact
    sticks throughout and (k_t = 2/7 k_n: tangential and normal modes share a frequency)
    the contact-point velocity is reversed, e_t = 1."""
    mu, v_t = 10.0, 2.0
    col, final, force, touching, out = _wall_oblique(mu, v_t)
    in_contact = touching & (force[:, 2] > 0)
    ratio = np.linalg.norm(force[in_contact, :2], axis=1) / force[in_contact, 2]
    # sticking regime: never near the Coulomb cap, |F_t| < mu |F_n| / 5 (closed form 0.571;
    # measured max 1.14 on the first contact step, where the slip is integrated over the
    # whole step and the overlap over the entry half-step)
    assert ratio.max() < mu / 5, ratio.max()
    assert abs(np.median(ratio) - 2.0 / 7.0 * v_t) < 0.02, np.median(ratio)
    # e_t = 1 within 2e-3, e_n = 1 within 1e-3 (tests/test_collision.py sticking tolerances)
    assert abs(out["e_t"] - 1.0) <= 2e-3, out
    assert abs(out["e_n"] - 1.0) <= 1e-3, out


@pytest.mark.parametrize("v", [10.0, 100.0])
@pytest.mark.parametrize("wall", [False, True])
def test_high_speed_impact(v, wall):
    """Hooke is velocity-independent: e_n and t_c as at v = 1. dt = t_c/50 keeps the
    overlap resolved (v dt = 0.02 of the peak overlap per step); the peak overlap is
    v sqrt(m_eff/k_n) times the damping factor: 0.149 d for a pair at v = 100."""
    m_eff = 1.0 if wall else 0.5
    t_c, e_closed = hooke_closed_form(K_REF, GAMMA_REF, m_eff)
    col = collision_setup(k_n=K_REF, gamma_n=GAMMA_REF, mu=0.0, v_normal=v, dt=t_c / 50, wall=wall)
    final, _ = rollout_collision(col)
    check_state(col.scene, final, col.state.n_particles, box=False)
    out = measure_collision(col)
    assert out["separated"] == 1.0
    # e_n and t_c within 1e-3 relative of the closed form (measured 3e-5, 2e-4)
    assert abs(out["e_n"] / e_closed - 1.0) <= 1e-3, (out, e_closed)
    assert abs(out["t_c"] / t_c - 1.0) <= 1e-3, (out, t_c)
    # sampled peak overlap within 2e-3 relative of the damped closed form (measured 3e-5),
    # and far from passing through (< 0.5 d)
    delta = hooke_max_overlap(K_REF, GAMMA_REF, v, m_eff)
    assert abs(out["max_overlap"] / delta - 1.0) <= 2e-3, (out["max_overlap"], delta)
    assert out["max_overlap"] < 0.5


# ==================================================================== grazing and touching
def _pair_overlap(s):
    d = s.position[0] - s.position[1]
    return s.radius[0] + s.radius[1] - jnp.sqrt(jnp.sum(d * d))


@functools.partial(jax.jit, static_argnums=(0, 1))
def _graze(scene, n_steps, params, state):
    """Final kinetic energy, its gradient in (params, initial positions), final state and
    the overlap of every step."""
    def final_ke(p, pos):
        fin, ov = jd.rollout(scene, p, state.replace(position=pos), n_steps, observe=_pair_overlap)
        return 0.5 * jnp.sum(fin.mass * jnp.sum(fin.velocity ** 2, -1)), (fin, ov)

    return jax.value_and_grad(final_ke, argnums=(0, 1), has_aux=True)(params, state.position)


GRAZE_SCENES = {friction: jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", friction=friction,
                                   neighbor_method="all_pairs") for friction in (False, True)}


@pytest.mark.parametrize("eps", [1e-3, 1e-6, 1e-10])
def test_grazing_contact(eps):
    """Impact parameter b = (R_i + R_j)(1 - eps): the straight-line overlap is at most
    eps d; normal speed at contact ~ sqrt(2 eps) v (v = 1). Frictionless elastic and
    frictional damped (mu = 0.5, gamma_n = 50) versions; gradients in every parameter
    and the initial positions."""
    b = 1.0 - eps
    dt = hooke_closed_form(K_REF, 0.0)[0] / 50
    n_steps = int(0.3 / dt)  # 0.3 d of travel: through the whole graze
    for friction, scene in GRAZE_SCENES.items():
        params = jd.make_params(scene, gamma_n=GAMMA_REF if friction else 0.0, dt=dt, gravity=(0, 0, 0))
        x = np.array([[-0.1, b, 0.0], [0.0, 0.0, 0.0]]) + 5.0  # sphere 0 moves +x past sphere 1
        state = jd.init_state(scene, params, x, 0.5, velocity=np.array([[1.0, 0, 0], [0, 0, 0]]),
                              overlap_tolerance=0.0)
        (ke, (final, overlap)), grads = _graze(scene, n_steps, params, state)
        check_state(scene, final, 2)
        assert all_finite(grads), grads
        overlap = np.asarray(overlap)
        # repulsion only shortens the straight-line approach: peak overlap <= eps (+1e-12)
        assert overlap.max() <= eps + 1e-12, (overlap.max(), eps)
        assert overlap[-1] < 0  # parted
        ke0, ke = 0.5, float(ke)
        p = np.asarray(jnp.sum(final.mass[:, None] * final.velocity, 0))
        # momentum conserved to 1e-12 (pair forces are exact negatives)
        np.testing.assert_allclose(p, [1.0, 0.0, 0.0], rtol=0, atol=1e-12)
        if not friction:
            # elastic, frictionless: kinetic energy conserved to 1e-6 relative
            # (contacts shorter than a step are sampled once or never)
            assert abs(ke / ke0 - 1.0) <= 1e-6, ke
        else:
            # damped, frictional: loses energy, never gains (1e-12 round-off)
            assert ke <= ke0 * (1 + 1e-12), ke


@pytest.mark.parametrize("contact_edges", ["sampled", "window"])
def test_exactly_touching_pair_at_start(contact_edges):
    """Overlap exactly 0 at t = 0 (centres 1.0 apart, representable), at rest, friction
    and rotation on, no gravity: no force, nothing moves, finite gradients (the contact
    mask, the impulse window's zero travel and every sqrt sit at their edge)."""
    scene = jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", neighbor_method="all_pairs",
                     contact_edges=contact_edges)
    params = jd.make_params(scene, dt=1e-4, gravity=(0, 0, 0))
    x = np.array([[4.5, 5.0, 5.0], [5.5, 5.0, 5.0]])
    state = jd.init_state(scene, params, x, 0.5, overlap_tolerance=0.0)
    assert float(jnp.abs(state.force).max()) == 0.0

    def loss(pos, p):
        fin, _ = jd.rollout(scene, p, state.replace(position=pos), 100)
        return jnp.sum(fin.force ** 2) + jnp.sum(fin.position), fin

    (_, fin), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))(state.position, params)
    check_state(scene, fin, 2)
    assert all_finite(grads), grads
    # at rest, untouched: positions unchanged to round-off (1e-15 d), no force
    np.testing.assert_allclose(np.asarray(fin.position), x, rtol=0, atol=1e-15)
    assert float(jnp.abs(fin.force).max()) == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("contact_edges", ["sampled", "window"])
def test_exactly_touching_column_under_gravity(contact_edges):
    """A vertical column of three grains exactly touching each other and the floor
    settles to the static overlaps 3 mg/k_n (wall), 2 mg/k_n, mg/k_n; with the default
    edges also d z_top/d k_n through the touching start equals the static closed form
    6 mg/k_n^2 (the window variant runs forward only: one more backward compile)."""
    scene = jd.Scene(box=(4.0, 4.0, 8.0), boundary="periodic_xy", walls=(jd.PlaneWall(),),
                     contact_edges=contact_edges)
    params = jd.make_params(scene, gamma_n=GAMMA_026)
    x = np.array([[2.0, 2.0, 0.5], [2.0, 2.0, 1.5], [2.0, 2.0, 2.5]])
    state = jd.init_state(scene, params, x, 0.5, overlap_tolerance=0.0)
    # 0.5 tau; e_n = 0.26 damps even the slowest column mode (rate ~ 0.2 gamma_n/2) by e^-25
    n_steps = 5000

    def top(k_n):
        p = params.replace(normal=jd.NormalParams(k_n, params.normal.gamma_n))
        fin, _ = jd.rollout(scene, p, state, n_steps, checkpoint=True)
        return fin.position[2, 2], fin

    if contact_edges == "sampled":
        (z_top, fin), dz_dk = jax.jit(jax.value_and_grad(top, has_aux=True))(params.normal.k_n)
        # gradient through the touching start: 6 mg/k_n^2 to 1e-3 relative
        assert np.isfinite(float(dz_dk))
        np.testing.assert_allclose(float(dz_dk), 6.0 / K_REF ** 2, rtol=1e-3)
    else:
        z_top, fin = jax.jit(top)(params.normal.k_n)
    check_state(scene, fin, 3, floor=True)
    z = np.asarray(fin.position[:, 2])
    overlaps = np.array([0.5 - z[0], 1.0 - (z[1] - z[0]), 1.0 - (z[2] - z[1])])
    # static overlaps 3, 2, 1 mg/k_n to 1e-3 relative
    np.testing.assert_allclose(overlaps, np.array([3.0, 2.0, 1.0]) / K_REF, rtol=1e-3)
    # exactly aligned: no sideways force, the column stays vertical (1e-15 d)
    np.testing.assert_allclose(np.asarray(fin.position[:, :2]), x[:, :2], rtol=0, atol=1e-15)


# ==================================================================== packings
HOLD_STEPS = 10_000  # 200 contact times at each stiffness
N_PACK, L_PACK = 100, 5.3  # ~3.6 layers of unit grains; 5.3 d: no row of touching grains closes around the box


def _floor_scene(friction=True, lxy=L_PACK, lz=12.0, **kw):
    return jd.Scene(box=(lxy, lxy, lz), boundary="periodic_xy", walls=(jd.PlaneWall(),), friction=friction, **kw)


N_STIFF, L_STIFF = 50, 3.6  # 3.4 layers of unit grains on a 3.6 x 3.6 floor


@pytest.fixture(scope="module")
def stiff_chain():
    """A random packing poured and settled (e_n = 0.26, mu = 0.5), then stiffened
    quasi-statically to k_n = 2e7 and 2e9 and held at rest at each with e_n = 0.88.

    An abrupt switch from k_n to 100 k_n releases 0.5 (100 k_n) delta^2 per contact and
    pops the pile (flights take ~0.1 tau, 1e4-1e5 stiff steps to settle), so k_n is
    raised by 10^(1/5) per 1000 steps with e_n = 0.26 damping (gamma_n = 498.5
    sqrt(k_n/2e5)), and the stored tangential displacements are scaled by k_t,old/k_t,new
    so that the frictional forces carry over (unscaled, every loaded spring would jump
    to the Coulomb cap and the pile would slip and creep down); the hold then runs the
    target grain, e_n = 0.88, at dt = t_c/50.
    """
    rng = np.random.default_rng(0)
    radius = np.full(N_STIFF, 0.5)
    x = random_column(rng, N_STIFF, L_STIFF, radius, N_STIFF * (np.pi / 6) / (0.35 * L_STIFF ** 2))
    scene = _floor_scene(lxy=L_STIFF, lz=10.0)
    params = jd.make_params(scene, gamma_n=GAMMA_026)
    state = jd.init_state(scene, params, x, 0.5)
    # pour and settle: at least 1e5 steps, then until a whole chunk stays below 1e-8 mg d
    # per grain (a rocking grain on a saddle never stops: no rolling resistance)
    regrowths, settle_ke = 0, []
    for chunk in range(6):
        state, ke, grown = jd.run(scene, params, state, 50_000, observe=ke_per_grain, chunk=50_000)
        regrowths += grown
        settle_ke.append(float(np.max(np.asarray(ke))))
        if chunk >= 1 and settle_ke[-1] < 1e-8:
            break
    results = {"regrowths": regrowths, "settle_ke": settle_ke}
    k_n, ramp = K_REF, 5
    for target in (2e7, 2e9):
        while k_n < target * (1 - 1e-9):
            k_n *= 10 ** (1.0 / ramp)
            dt = hooke_closed_form(k_n, scaled_gamma(k_n))[0] / 50
            p = jd.make_params(scene, k_n=k_n, gamma_n=scaled_gamma(k_n, GAMMA_026), dt=dt)
            # same tangential forces with the stiffer spring: Delta s_t scaled by k_t,old/k_t,new
            shrink = 10 ** (-1.0 / ramp)
            state = state.replace(history=state.history * shrink, wall_history=state.wall_history * shrink)
            state, _, grown = jd.run(scene, p, state, 1000, chunk=1000)
            results["regrowths"] += grown
        state, _, grown = jd.run(scene, p, state, 5000, chunk=5000)  # let the last increment settle
        results["regrowths"] += grown
        k_n = target
        t_c, e_n = hooke_closed_form(k_n, scaled_gamma(k_n))
        p = jd.make_params(scene, k_n=k_n, gamma_n=scaled_gamma(k_n), dt=t_c / 50)
        energy = functools.partial(A.total_energy, scene, p)
        start = state
        state, (ke, e_tot), grown = jd.run(scene, p, state, HOLD_STEPS, chunk=HOLD_STEPS,
                                           observe=lambda s: (ke_per_grain(s), energy(s)))
        results[target] = dict(scene=scene, params=p, e_n=e_n, start=start, final=state,
                               ke=np.asarray(ke), energy=np.asarray(e_tot), e0=float(energy(start)),
                               regrowths=grown)
    return results


@pytest.mark.slow
@pytest.mark.parametrize("k_n", [2e7, 2e9])
def test_stiff_grains_packing_held_at_rest(stiff_chain, k_n):
    """k_n = 2e7 and 2e9 (delta/d ~ 1e-7 and 1e-9), gamma_n = 50 sqrt(k_n/2e5) (e_n =
    0.883), dt = t_c/50 (1e-5 and 1e-6 tau), HOLD_STEPS steps held under gravity."""
    r = stiff_chain[k_n]
    scene, final = r["scene"], r["final"]
    assert abs(r["e_n"] - 0.883) < 1e-3
    # precondition: the soft pile settled (max KE per grain over the last settling chunk)
    assert stiff_chain["settle_ke"][-1] < 1e-7, stiff_chain["settle_ke"]
    rel, wall = check_state(scene, final, N_STIFF, floor=True)
    ke, energy = r["ke"], r["energy"]
    rise = float(np.max(energy - r["e0"]))
    print(f"k_n={k_n:.0e}: settle KE {np.array2string(np.array(stiff_chain['settle_ke']), precision=1)}; "
          f"hold KE/grain first {ke[0]:.2e} max {ke.max():.2e} last {ke[-1]:.2e}; E - E0 max {rise:.2e}; "
          f"max contact force pair {rel * k_n:.2f} wall {wall * k_n:.2f} mg; "
          f"regrowths {stiff_chain['regrowths']} + {r['regrowths']}")
    # at rest: translational KE per grain below 1e-6 mg d throughout the hold (measured
    # max 2.8e-8 at 2e7, 5.4e-8 at 2e9)
    assert ke.max() < 1e-6, ke.max()
    # no creep: (1) KE does not grow (the last quarter stays below twice the first
    # quarter's peak, or below 1e-7 mg d per grain: a rocking grain's phase), and
    # (2) the total mechanical energy never rises above its start by more than 1e-10 mg d
    # per grain (a damped system; velocity Verlet's bounded shadow-energy fluctuation only;
    # measured: E only decreases, by 7e-9 and 9e-11 mg d in total)
    quarter = len(ke) // 4
    assert ke[-quarter:].max() <= max(2 * ke[:quarter].max(), 1e-7), (ke[:quarter].max(), ke[-quarter:].max())
    assert rise <= 1e-10 * N_STIFF, rise
    # static overlaps ~ (layers x mg)/k_n: every contact force below 20 mg (3.4 layers;
    # measured 7.5 mg between grains, 9.5 mg on the floor)
    assert rel < 20.0 / k_n and wall < 20.0 / k_n, (rel * k_n, wall * k_n)
    # the pile did not move: largest displacement over the hold < 1e-4 d
    disp = min_image(np.asarray(final.position) - np.asarray(r["start"].position), scene)
    assert np.abs(disp).max() < 1e-4, np.abs(disp).max()


@pytest.mark.slow
def test_dense_packing_long_run():
    """100 reference grains (mu = 0.5, e_n = 0.88) poured from a loose column (phi 0.35)
    onto a flat floor and run 1e5 steps (10 tau) under gravity into a jammed pile."""
    rng = np.random.default_rng(1)
    radius = np.full(N_PACK, 0.5)
    height = N_PACK * (np.pi / 6) / (0.35 * L_PACK ** 2)
    x = random_column(rng, N_PACK, L_PACK, radius, height)
    scene = _floor_scene()
    params = jd.make_params(scene)
    state = jd.init_state(scene, params, x, 0.5)
    energy = functools.partial(A.total_energy, scene, params)

    def observe(s):
        return ke_per_grain(s), jnp.max(s.radius - s.position[:, 2]), energy(s)

    n_steps = 100_000
    final, (ke, wall_overlap, e_tot), regrowths = jd.run(scene, params, state, n_steps, observe=observe,
                                                         chunk=25_000, observe_every=10)
    rel, wall = check_state(scene, final, N_PACK, floor=True)
    ke, wall_overlap, e_tot = np.asarray(ke), np.asarray(wall_overlap), np.asarray(e_tot)
    windows = ke.reshape(10, -1).mean(1)
    rise = float(np.max(e_tot - np.minimum.accumulate(e_tot))) / N_PACK
    print(f"KE/grain peak {ke.max():.2e} last {ke[-1]:.2e}, per tau {np.array2string(windows, precision=2)}; "
          f"E rise above its running minimum {rise:.1e} per grain; "
          f"max overlap pair {rel:.2e} wall {wall:.2e} (run max wall {wall_overlap.max():.2e}); regrowths {regrowths}")
    # no burst: a damped system's total energy (kinetic, gravitational, elastic) never
    # rises; above its running minimum by at most 1e-12 mg d per grain (measured 4.5e-15,
    # float64 round-off, with the code of 2026-12-24 before the slot rounding and with a
    # flat pair kernel tried that day). (The kinetic energy alone may rise: a rocking grain
    # or a small collapse releases potential energy. Runs from this start moved by 1e-12 d
    # rose by more than 1.5x from one tau to the next in 1 of 7 runs of each of those
    # codes: no criterion of stability.)
    assert rise < 1e-12, rise
    # and the pile comes to rest: the last tau's mean KE is below 1e-3 of the peak
    # (measured 2.5e-4 on the trajectory of the code before the slot rounding; over the
    # moved starts 1e-6 to 2e-3: one of them, at 1.9e-3, would fail this bound too)
    assert windows[-1] < 1e-3 * ke.max(), (windows, ke.max())
    # impacts while pouring from <= height: wall overlap < 2 v_max sqrt(m/k_n), v_max = sqrt(2 g height)
    assert wall_overlap.max() < 2 * math.sqrt(2 * height) * math.sqrt(1.0 / K_REF)
    # at rest: overlaps a small fraction of d, ~ layers x mg/k_n: < 1e-3 d (brief) and
    # < 20 x 3.6 mg/k_n = 3.6e-4 d
    assert rel < 3.6e-4 and wall < 3.6e-4, (rel, wall)
    # no grain below the floor (centre above the wall by R minus the static overlap)
    assert float(jnp.min(final.position[:, 2])) > 0.5 - 3.6e-4


@pytest.mark.slow
def test_polydisperse_size_ratio_three():
    """60 grains, radii uniform in [1/6, 1/2] (size ratio 3, max_diameter = 1), masses
    (2R)^3 (same density), poured from a loose column (phi 0.3) on a 4 x 4 floor, mu =
    0.5, e_n = 0.26 (gamma_n = 498.5, to settle within the run), dt = t_c/21 of the
    lightest pair (m_eff = 1/54, t_c = 9.6e-4 tau: the validator's no-warning range),
    8e4 steps (3.6 tau). Started with minimal neighbour capacity so the list must grow
    (regrowths counted, none silent)."""
    rng = np.random.default_rng(2)
    n, lxy = 60, 4.0
    radius = rng.uniform(1.0 / 6.0, 0.5, n)
    radius[:2] = 1.0 / 6.0, 0.5  # both extremes present
    height = np.sum(4 / 3 * np.pi * radius ** 3) / (0.3 * lxy ** 2)
    x = random_column(rng, n, lxy, radius, height)
    scene = _floor_scene(lxy=lxy, lz=10.0)
    m_light = (2 * radius.min()) ** 3
    t_c = hooke_closed_form(K_REF, GAMMA_026, m_light / 2)[0]
    params = jd.make_params(scene, gamma_n=GAMMA_026, dt=t_c / 21)
    state = jd.init_state(scene, params, x, radius, extra_capacity=0)
    np.testing.assert_allclose(np.asarray(state.mass), (2 * radius) ** 3)
    k0 = state.neighbor.idx.shape[1]
    r = jnp.asarray(radius)

    def observe(s):
        idx = s.neighbor.idx
        j = jnp.where(idx < n, idx, 0)
        d = s.position[:, None, :] - s.position[j]
        d = d.at[..., :2].set(d[..., :2] - lxy * jnp.round(d[..., :2] / lxy))
        rsum = r[:, None] + r[j]
        rel = jnp.where(idx < n, (rsum - jnp.sqrt(jnp.sum(d * d, -1))) / rsum, -1.0)
        z_cm = jnp.sum(s.mass * s.position[:, 2]) / jnp.sum(s.mass)
        return ke_per_grain(s), jnp.max(rel), z_cm

    n_steps = 80_000
    final, (ke, rel_run, z_cm), regrowths = jd.run(scene, params, state, n_steps, observe=observe, chunk=20_000)
    rel, wall = check_state(scene, final, n, floor=True)
    ke, rel_run, z_cm = np.asarray(ke), np.asarray(rel_run), np.asarray(z_cm)
    windows = ke.reshape(10, -1).mean(1)
    fmt = {"float": "{:.2e}".format}
    print(f"KE/grain peak {ke.max():.2e} per window {np.array2string(windows, formatter=fmt)}; z_cm "
          f"{np.array2string(z_cm[::n_steps // 10], precision=3)} -> {z_cm[-1]:.3f}; max rel overlap run "
          f"{rel_run.max():.2e} final {rel:.2e}; wall {wall:.2e}; regrowths {regrowths}, K {k0} -> "
          f"{final.neighbor.idx.shape[1]}")
    # the list had to grow and did (overflow caught, chunk re-run), and ended clean
    assert regrowths >= 1 and final.neighbor.idx.shape[1] > k0
    # no grain passes through another: overlap / (R_i + R_j) < 2e-2 over the whole run
    # (pouring impacts at v <= sqrt(2 g h) ~ 2: v sqrt(m_eff/k_n) / (1/3) ~ 1e-3 for two
    # small grains)
    assert rel_run.max() < 2e-2, rel_run.max()
    # settled: the bed formed and only creeps down (centre of mass 1.48 -> 0.78 d; over the
    # last 20% it moved down by < 0.03 d, measured 0.012: small grains still sifting into
    # the pores), and the mean KE of the last window is below 5e-2 of the peak (measured
    # 1.2e-2: grains rolling on the flat floor, which has no rolling resistance)
    drift = z_cm[-1] - z_cm[-n_steps // 5]
    assert -0.03 < drift <= 0.0, drift
    assert z_cm[-1] < 0.6 * z_cm[0], z_cm[[0, -1]]
    assert windows[-1] < 5e-2 * ke.max(), (windows, ke.max())
    # at rest: relative overlaps < 1e-3, no grain below the floor (wall overlap < 1e-3 d)
    assert rel < 1e-3 and wall < 1e-3, (rel, wall)


# ==================================================================== long gradients
@pytest.mark.slow
def test_gradient_through_frictional_collision_sequence():
    """Four spinning grains rattling between a frictional floor (z = 0) and ceiling
    (z = 2) and off each other in an x,y-periodic box, speeds ~3 d/tau, gravity on,
    1e4 steps (1 tau, dozens of impacts), reverse mode through a checkpointed rollout:
    d KE_final / d (k_n, gamma_n, mu) finite (norm printed, not bounded: the collision
    sequence is chaotic); checked against forward mode (same derivative, other code path)."""
    scene = jd.Scene(box=(4.0, 4.0, 4.0), boundary="periodic_xy", neighbor_method="all_pairs",
                     walls=(jd.PlaneWall((0.0, 0.0, 1.0)), jd.PlaneWall((0.0, 0.0, -1.0))))
    params = jd.make_params(scene, gamma_t=5.0, wall_offset=(0.0, -2.0))  # ceiling: -z = -2
    rng = np.random.default_rng(3)
    x = np.array([[1.0, 1.0, 0.7], [2.2, 1.1, 1.3], [1.3, 2.4, 1.0], [2.6, 2.7, 0.9]])
    v = rng.normal(size=(4, 3)) * 2.0
    w = rng.normal(size=(4, 3)) * 5.0
    state = jd.init_state(scene, params, x, 0.5, velocity=v, angular_velocity=w)
    n_steps = 10_000

    def observe(s):
        d = s.position[:, None, :] - s.position[None, :, :]
        d = d.at[..., :2].set(d[..., :2] - 4.0 * jnp.round(d[..., :2] / 4.0))
        pairs = (jnp.sum(jnp.sum(d * d, -1) < 1.0) - 4) // 2
        return jnp.sum(s.position[:, 2] < 0.5) + jnp.sum(s.position[:, 2] > 1.5), pairs

    def final_ke(k_n, gamma_n, mu):
        p = params.replace(normal=jd.NormalParams(k_n, gamma_n),
                           tangential=jd.TangentialParams(params.tangential.k_t, params.tangential.gamma_t, mu))
        fin, wall_contacts = jd.rollout(scene, p, state, n_steps, checkpoint=True, observe=observe)
        return 0.5 * jnp.sum(fin.mass * jnp.sum(fin.velocity ** 2, -1)), (fin, wall_contacts)

    args = (params.normal.k_n, params.normal.gamma_n, params.tangential.mu)
    (ke, (final, wall_contacts)), grads = jax.jit(jax.value_and_grad(final_ke, argnums=(0, 1, 2), has_aux=True))(*args)
    check_state(scene, final, 4, floor=True)
    assert np.all(np.asarray(final.position[:, 2]) < 2.0)  # none through the ceiling
    grads = np.array([float(g) for g in grads])
    wall_steps, pair_steps = (int(np.sum(np.asarray(c))) for c in wall_contacts)
    print(f"KE final {float(ke):.4g} (initial {0.5 * np.sum(v ** 2):.4g}); d KE/d (k_n, gamma_n, mu) = {grads}; "
          f"norm {np.linalg.norm(grads):.3e}; contact steps wall {wall_steps} pair {pair_steps}")
    assert np.all(np.isfinite(grads)), grads
    # a real collision sequence: > 5 wall impacts' and > 2 pair impacts' worth of contact
    # steps (~50 steps each)
    assert wall_steps > 250 and pair_steps > 100, (wall_steps, pair_steps)
    # forward mode along a direction equals reverse mode contracted with it (rtol 1e-6)
    direction = (jnp.float64(1e5), jnp.float64(10.0), jnp.float64(0.1))
    _, tangent = jax.jit(lambda *a: jax.jvp(lambda *b: final_ke(*b)[0], a, direction))(*args)
    expected = float(np.dot(grads, np.asarray(direction)))
    np.testing.assert_allclose(float(tangent), expected, rtol=1e-6)
