"""Conservation laws of the contact law + velocity-Verlet integrator (PHYSICS.md units:
d = 1, m = 1, g = 1, tau = sqrt(d/g); float64 via tests/conftest.py).

- Energy (gamma_n = gamma_t = 0, no gravity): E = translational + rotational kinetic energy
  (I = 0.4 m R^2) + sum over contacts of 0.5 k_n delta^2 + 0.5 k_t |Delta s_t|^2.
  The history spring of PHYSICS.md "is forgotten when the contact breaks": whatever elastic
  energy 0.5 k_t |Delta s_t|^2 it still holds at that moment leaves the system (LAMMPS
  gran/hooke/history does the same). For head-on-ish binary impacts with k_t = 2/7 k_n the
  tangential and normal modes have the same frequency and Delta s_t returns to ~0 at
  separation, but grazing contacts (shorter than t_c) and multi-contact events break with
  a loaded spring, which costs ~1-2% of E over a few tau in the gas below. So with friction
  the conserved quantity is E + D, D = sum over broken contacts of the spring energy at
  their last contact step. D is tracked from the observed states.
- Linear momentum: pair forces are exact negatives (each row summed on its own), so
  sum m v is conserved to round-off with damping and friction in a periodic box.
- Angular momentum: only in a free (non-periodic) boundary; in a periodic box a grain's
  lever arm x is defined only modulo the box (images), so L is neither defined nor conserved.
"""
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import analysis as A

N_GAS = 40
BOX = 6.0  # every side >= 3 (max_diameter + skin) = 3.3 for the cell list
K_N = 1e4
K_T = 2.0 / 7.0 * K_N
T_C = math.pi / math.sqrt(K_N / 0.5)  # Hooke, two unit spheres


def random_gas(n, box, seed, min_dist=1.05):
    """Non-overlapping centres in a periodic cube (rejection sampling, minimum image)."""
    rng = np.random.default_rng(seed)
    pts = []
    while len(pts) < n:
        p = rng.uniform(0.0, box, 3)
        ok = True
        for q in pts:
            d = p - q
            d -= box * np.round(d / box)
            if np.linalg.norm(d) < min_dist:
                ok = False
                break
        if ok:
            pts.append(p)
    return np.array(pts), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))


def _pair_geometry(s, box):
    """Per neighbour slot (N, K): partner index, contact mask, overlap (minimum image)."""
    idx = s.neighbor.idx
    n = s.position.shape[0]
    valid = idx < n
    j = jnp.where(valid, idx, 0)
    d = s.position[:, None, :] - s.position[j]
    if box is not None:
        d = d - box * jnp.round(d / box)
    r = jnp.sqrt(jnp.sum(d * d, -1))
    rsum = s.radius[:, None] + s.radius[j]
    contact = valid & (r < rsum)
    return idx, d, r, contact, jnp.where(contact, rsum - r, 0.0)


def energy_observer(scene, params, k_t):
    """Total energy (`analysis.total_energy`) and, per neighbour slot, the partner index,
    the tangential spring's energy (each pair listed twice, half each) and the positions."""
    box = jnp.asarray(scene.box)

    def observe(s):
        idx, _, _, contact, _ = _pair_geometry(s, box)
        spring = jnp.zeros(idx.shape, s.position.dtype)
        if s.history is not None:
            spring = jnp.where(contact, 0.25 * k_t * jnp.sum(s.history ** 2, -1), 0.0)
        return A.total_energy(scene, params, s), idx, spring, s.position
    return observe


def broken_spring_energy(idx, spring, pos, box, radius_sum=1.0):
    """D(t): cumulative spring energy of the slots in contact at step t whose pair is no
    longer in contact at t + 1 (matched by partner id, so rebuilds do not matter)."""
    n_t, n = idx.shape[:2]
    j = np.where(idx < n, idx, 0)
    tt = np.arange(n_t - 1)[:, None, None]
    ii = np.arange(n)[None, :, None]
    d = pos[1:][tt, ii, :] - pos[1:][tt, j[:-1], :]
    d -= box * np.round(d / box)
    still = (d ** 2).sum(-1) < radius_sum ** 2
    loss = np.where(still, 0.0, spring[:-1]).sum((1, 2))
    return np.concatenate([[0.0], np.cumsum(loss)])


def run_gas(friction, div, t_end=3.0, seed=0):
    scene = jd.Scene(box=(BOX, BOX, BOX), boundary="periodic", friction=friction)
    dt = T_C / div
    params = jd.make_params(scene, k_n=K_N, gamma_n=0.0, gamma_t=0.0, mu=1e6, dt=dt, gravity=(0.0, 0.0, 0.0))
    x, v, w = random_gas(N_GAS, BOX, seed)
    state = jd.init_state(scene, params, x, 0.5, velocity=v, angular_velocity=w if friction else None)
    observe = energy_observer(scene, params, K_T)
    e0 = float(observe(state)[0])
    n = int(round(t_end / dt))
    _, (energy, idx, spring, pos), _ = jd.run(scene, params, state, n, observe=observe, chunk=n)
    energy, idx, spring, pos = (np.asarray(a) for a in (energy, idx, spring, pos))
    return e0, energy, idx, spring, pos


def test_energy_frictionless_gas():
    """Frictionless Hooke gas, no damping: E conserved by velocity Verlet."""
    drift = {}
    for div in (40, 80):
        e0, energy, idx, _, pos = run_gas(False, div)
        # many collisions: at least 50 contact starts (pairs in contact, summed over time /
        # contact duration in steps)
        n_contact_steps = 0.5 * np.sum(np.asarray(_contact_counts(idx, pos)))
        assert n_contact_steps / div > 50, n_contact_steps / div
        drift[div] = np.max(np.abs(energy - e0)) / e0
    # bound: max relative energy error over 3 tau (~100 collisions) <= 1e-3 at dt = t_c/40
    assert drift[40] <= 1e-3, drift
    # and smaller at dt/2
    assert drift[80] < drift[40], drift


def _contact_counts(idx, pos):
    n = idx.shape[1]
    j = np.where(idx < n, idx, 0)
    tt = np.arange(idx.shape[0])[:, None, None]
    d = pos[tt, np.arange(n)[None, :, None], :] - pos[tt, j, :]
    d -= BOX * np.round(d / BOX)
    return ((idx < n) & ((d ** 2).sum(-1) < 1.0)).sum((1, 2))


def test_energy_frictional_gas():
    """Friction with mu = 1e6 (never slides), rotation on, gamma_n = gamma_t = 0:
    E + D conserved, D = spring energy dropped by breaking contacts (module docstring)."""
    drift, dropped = {}, {}
    for div in (40, 80):
        e0, energy, idx, spring, pos = run_gas(True, div)
        d = broken_spring_energy(idx, spring, pos, BOX)
        drift[div] = np.max(np.abs(energy + d - e0)) / e0
        dropped[div] = d[-1] / e0
        # D is a loss: never negative, and E itself only loses what D accounts for
        assert np.all(np.diff(d) >= 0)
    # bound: max |E + D - E0| / E0 <= 5e-3 at dt = t_c/40 over 3 tau (measured ~3e-3;
    # first order in dt because D is sampled at the last contact step, not at separation)
    assert drift[40] <= 5e-3, drift
    assert drift[80] < drift[40], drift
    # the accounting matters: the spring energy dropped at breaks is well above the bound
    assert dropped[40] > 2 * 5e-3 and dropped[80] > 2 * 5e-3, dropped


def test_linear_momentum_periodic_with_friction():
    scene = jd.Scene(box=(BOX, BOX, BOX), boundary="periodic")
    params = jd.make_params(scene, k_n=K_N, gamma_n=50.0, gamma_t=20.0, mu=0.5, dt=T_C / 50,
                            gravity=(0.0, 0.0, 0.0))
    x, v, w = random_gas(N_GAS, BOX, seed=3)
    v = 2.0 * v
    state = jd.init_state(scene, params, x, 0.5, velocity=v, angular_velocity=w)

    def observe(s):
        return jnp.sum(s.mass[:, None] * s.velocity, 0), jnp.sum(_pair_geometry(s, BOX)[3])

    p0 = np.asarray(jnp.sum(state.mass[:, None] * state.velocity, 0))
    scale = float(np.sum(np.asarray(state.mass)[:, None] * np.abs(v)))
    _, (p, n_contacts), _ = jd.run(scene, params, state, 3000, observe=observe, chunk=3000)
    p, n_contacts = np.asarray(p), np.asarray(n_contacts)
    assert n_contacts.sum() / 2 / 50 > 30  # > 30 contacts' worth of contact steps
    # tolerance: |sum m v - P0| <= 1e-12 sum m |v| (round-off)
    assert np.max(np.abs(p - p0)) <= 1e-12 * scale, (np.max(np.abs(p - p0)), scale)


@pytest.mark.slow
def test_angular_momentum_free_cluster():
    """Free boundary, all_pairs, friction and rotation, gamma_t = 0 so F_t = -k_t Delta s_t
    (the stored history, also when capped). The LAMMPS law applies the torque -R_i n x F_t
    with lever R_i instead of the true contact-point lever, so per pair
        dL/dt = r_ij x F + tau_i + tau_j = (R_i + R_j - delta) n x F - (R_i + R_j) n x F_t
              = -delta n x F_t   (about the origin).
    Velocity Verlet changes L over a step by exactly the trapezoid of the total torque
    (the drift term dt v x m v vanishes), so Delta L = int sum_pairs -delta n x F_t dt,
    computed here from the states (positions, history), not from the engine's forces."""
    rng = np.random.default_rng(1)
    n = 24
    pts = []
    while len(pts) < n:
        p = rng.uniform(-2.2, 2.2, 3)
        if all(np.linalg.norm(p - q) > 1.05 for q in pts):
            pts.append(p)
    x = np.array(pts) + np.array([0.3, -0.2, 0.1])  # off the origin: lever arms matter
    v = -0.6 * (x - x.mean(0)) + 0.3 * rng.normal(size=(n, 3))  # converging: many contacts
    w = 2.0 * rng.normal(size=(n, 3))
    scene = jd.Scene(box=(40.0, 40.0, 40.0), boundary="free", neighbor_method="all_pairs")
    dt = T_C / 50
    params = jd.make_params(scene, k_n=K_N, gamma_n=50.0, gamma_t=0.0, mu=0.5, dt=dt, gravity=(0.0, 0.0, 0.0))
    state = jd.init_state(scene, params, x, 0.5, velocity=v, angular_velocity=w)

    def observe(s):
        inertia = 0.4 * s.mass * s.radius ** 2
        L = jnp.sum(jnp.cross(s.position, s.mass[:, None] * s.velocity), 0) + jnp.sum(
            inertia[:, None] * s.angular_velocity, 0)
        _, d, r, contact, overlap = _pair_geometry(s, None)
        normal = d / jnp.where(contact, r, 1.0)[..., None]
        f_t = jnp.where(contact[..., None], -K_T * s.history, 0.0)
        f_t_mag = jnp.linalg.norm(f_t, axis=-1)
        rsum = jnp.where(contact, overlap + r, 0.0)
        # full list: each pair twice (n and F_t both flip, so both copies agree) -> 1/2
        g = 0.5 * jnp.sum(-overlap[..., None] * jnp.cross(normal, f_t), (0, 1))
        bound = 0.5 * jnp.sum(overlap * f_t_mag)
        lever = 0.5 * jnp.sum(rsum * f_t_mag)
        g_wrong = 0.5 * jnp.sum(2.0 * rsum[..., None] * jnp.cross(normal, f_t), (0, 1))
        return L, g, bound, lever, g_wrong, 0.5 * jnp.sum(contact)

    L0, g0 = (np.asarray(a) for a in observe(state)[:2])
    _, obs, _ = jd.run(scene, params, state, 3000, observe=observe, chunk=3000)
    L, g, bound, lever, g_wrong, n_contacts = (np.asarray(a) for a in obs)
    assert n_contacts.sum() / 50 > 30  # > 30 contacts' worth of contact steps
    dL = L[-1] - L0
    g_all = np.vstack([g0[None], g])
    predicted = dt * 0.5 * (g_all[1:] + g_all[:-1]).sum(0)
    roundoff = 1e-12 * float(np.sum(np.abs(np.cross(x, v))) + np.abs(w).sum())
    bound_int = dt * bound.sum()
    # the torque-lever defect accounts for Delta L exactly (to 1e-9 of |L0| + round-off)
    assert np.max(np.abs(dL - predicted)) <= 1e-9 * np.linalg.norm(L0) + roundoff, (dL, predicted)
    # bound: |Delta L| <= 1.5 int sum_pairs delta |F_t| dt + round-off
    assert np.linalg.norm(dL) <= 1.5 * bound_int + roundoff, (dL, bound_int)
    assert np.linalg.norm(dL) > 1e-3 * bound_int  # the defect is really there (not zero)
    # a wrong torque sign (+R_i n x F_t) would change L by about
    # Delta L + int sum_pairs 2 (R_i + R_j) n x F_t dt, far outside the bound:
    wrong = dL + dt * g_wrong.sum(0)
    assert np.linalg.norm(wrong) > 10 * 1.5 * bound_int, (wrong, bound_int)
    # and the bound is much smaller than the full lever integral int sum (R_i+R_j)|F_t| dt
    assert bound_int < 0.05 * dt * lever.sum(), (bound_int, dt * lever.sum())
