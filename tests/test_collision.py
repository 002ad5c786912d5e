"""Binary collisions against closed forms (PHYSICS.md "Contact model" and "Reference parameter set").

Units: d = 1, m = 1, g = 1, tau = sqrt(d/g). Sphere 0 has d = 1, m = 1; sphere 1 has the
same density (m proportional to R^3). Every run is float64 (tests/conftest.py).

Hookean closed form (m_eff = m0 m1 / (m0 + m1); 1/2 for two unit spheres, m for a wall):
    w = sqrt(k_n/m_eff - gamma_n^2/4),  t_c = pi/w,  e_n = exp(-gamma_n t_c/2).
"""
import math

import numpy as np
import pytest

from jaxdem.scenes.collision import collide, collision_setup

HOOKE_CASES = [(2e5, 50.0), (2e5, 272.5), (2e5, 498.5), (2e7, 500.0)]


def hooke_closed_form(k_n, gamma_n, m_eff):
    w = math.sqrt(k_n / m_eff - gamma_n ** 2 / 4.0)
    t_c = math.pi / w
    return t_c, math.exp(-gamma_n * t_c / 2.0)


def rel(a, b):
    return abs(a - b) / abs(b)


def _hooke_errors(k_n, gamma_n, m_eff, div, **kw):
    t_c, e_n = hooke_closed_form(k_n, gamma_n, m_eff)
    r = collide(k_n=k_n, gamma_n=gamma_n, dt=t_c / div, **kw)
    assert r["separated"]
    return rel(r["e_n"], e_n), rel(r["t_c"], t_c)


# ---------------------------------------------------------------- Hooke, normal impacts
@pytest.mark.parametrize("k_n,gamma_n", HOOKE_CASES)
def test_hooke_restitution_and_contact_time(k_n, gamma_n):
    """Two unit spheres (m_eff = 1/2), default ("extrapolated") integrator, head-on at v = 1."""
    e50, t50 = _hooke_errors(k_n, gamma_n, 0.5, 50)
    e100, t100 = _hooke_errors(k_n, gamma_n, 0.5, 100)
    # tolerance: relative error <= 1e-3 at dt = t_c/50 (float64)
    assert e50 <= 1e-3 and t50 <= 1e-3, (e50, t50)
    # convergence: the error at dt = t_c/100 is strictly smaller than at t_c/50
    assert e100 < e50 and t100 < t50, (e50, e100, t50, t100)
    # t_c is documented second order for the "extrapolated" integrator: error ratio > 3
    # for halving dt (4 for exact second order; measured 3.8-3.9)
    assert t50 / t100 > 3.0, t50 / t100


def test_hooke_sphere_on_wall():
    """Sphere (m = 1) on the wall z = 0: R_wall -> infinity, m_eff = m = 1."""
    col = collision_setup(k_n=2e5, gamma_n=50.0, wall=True)
    assert col.wall and float(col.state.mass[0]) == 1.0
    e50, t50 = _hooke_errors(2e5, 50.0, 1.0, 50, wall=True)
    e100, t100 = _hooke_errors(2e5, 50.0, 1.0, 100, wall=True)
    # tolerance: relative error <= 1e-3 at t_c/50, smaller at t_c/100
    assert e50 <= 1e-3 and t50 <= 1e-3, (e50, t50)
    assert e100 < e50 and t100 < t50, (e50, e100, t50, t100)
    # the sphere-pair m_eff = 1/2 would give a contact time sqrt(2) shorter: make sure the
    # wall really uses m_eff = 1 (this would fail by ~29% otherwise)
    t_pair, _ = hooke_closed_form(2e5, 50.0, 0.5)
    r = collide(k_n=2e5, gamma_n=50.0, dt=t_pair / 50, wall=True)
    assert rel(r["t_c"], t_pair) > 0.2


def test_hooke_radius_ratio_two():
    """R_1/R_0 = 2 at equal density: m_1 = 8 m_0, m_eff = m0 m1/(m0 + m1) = 8/9."""
    col = collision_setup(k_n=2e5, gamma_n=50.0, radius_ratio=2.0)
    m0, m1 = (float(m) for m in col.state.mass)
    # masses scale as R^3 (exact)
    assert m0 == 1.0 and m1 == 8.0
    m_eff = m0 * m1 / (m0 + m1)
    e50, t50 = _hooke_errors(2e5, 50.0, m_eff, 50, radius_ratio=2.0)
    e100, t100 = _hooke_errors(2e5, 50.0, m_eff, 100, radius_ratio=2.0)
    # tolerance: relative error <= 1e-3 at t_c/50, smaller at t_c/100
    assert e50 <= 1e-3 and t50 <= 1e-3, (e50, t50)
    assert e100 < e50 and t100 < t50, (e50, e100, t50, t100)


def test_hooke_restitution_generic_step_fraction():
    """At dt = t_c/integer (entry phase 1/2) the contact ends at the same phase of a step
    as it started and the O(dt) errors of entry and exit cancel. At a generic dt the
    dashpot force at separation (-gamma_n m_eff v_n, not zero) is switched off at a step
    boundary, so e_n carries an error of order gamma_n dt (first order in dt, for both
    integrators). Documented behaviour: bounded by gamma_n dt, and decreasing with dt."""
    k_n, gamma_n = 2e5, 50.0
    t_c, e_n = hooke_closed_form(k_n, gamma_n, 0.5)
    errs = []
    for div in (100.5, 200.5):
        dt = t_c / div
        r = collide(k_n=k_n, gamma_n=gamma_n, dt=dt)
        err = rel(r["e_n"], e_n)
        # bound: relative e_n error <= gamma_n dt (the relative impulse of one step of the
        # separation-time dashpot force)
        assert err <= gamma_n * dt, (div, err, gamma_n * dt)
        errs.append(err)
    # decreasing with dt
    assert errs[1] < errs[0], errs


@pytest.mark.parametrize("k_n,gamma_n", [(2e5, 50.0), (2e5, 272.5), (2e5, 498.5)])
def test_lammps_integrator_is_first_order(k_n, gamma_n):
    """Documented behaviour (Scene docstring): integrator="lammps" (LAMMPS fix nve/sphere)
    lets the dashpot see half-step velocities, which is first order in dt for damped
    contacts: the t_c error roughly halves when dt halves."""
    _, t50 = _hooke_errors(k_n, gamma_n, 0.5, 50, integrator="lammps")
    _, t100 = _hooke_errors(k_n, gamma_n, 0.5, 100, integrator="lammps")
    ratio = t50 / t100
    # first order: ratio of errors between 1.6 and 2.4 (2 exactly for first order)
    assert 1.6 <= ratio <= 2.4, (t50, t100, ratio)
    # and clearly worse than the default integrator at the same dt (factor > 3)
    _, t50_ext = _hooke_errors(k_n, gamma_n, 0.5, 50)
    assert t50 > 3 * t50_ext, (t50, t50_ext)


# ---------------------------------------------------------------- Hertz
def hertz_contact_time(k, m_eff, v):
    """Undamped Hertz F = k delta^(3/2): delta_max = (5 m v^2 / (4 k))^(2/5),
    t_c = 2 (delta_max / v) int_0^1 dx / sqrt(1 - x^(5/2)),
    int = (2/5) B(2/5, 1/2) = 1.47164 -> t_c = 3.21807 (m_eff/k)^(2/5) v^(-1/5)."""
    integral = 0.4 * math.gamma(0.4) * math.gamma(0.5) / math.gamma(0.9)
    return 2.0 * integral * (1.25) ** 0.4 * (m_eff / k) ** 0.4 * v ** -0.2


@pytest.mark.parametrize("v", [0.5, 2.0])
def test_hertz_elastic_contact_time(v):
    k_n = 2e5
    t_c = hertz_contact_time(k_n, 0.5, v)
    # PHYSICS.md's rounded constant 3.218 agrees with the exact 3.21807 to 3e-5
    assert rel(3.218 * (0.5 / k_n) ** 0.4 * v ** -0.2, t_c) < 3e-5
    r = collide(model="hertz", k_n=k_n, gamma_n=0.0, v_normal=v, dt=t_c / 200)
    # tolerance: relative error of t_c <= 1e-3 at dt = t_c/200; elastic, so e_n = 1 to 1e-3
    assert rel(r["t_c"], t_c) <= 1e-3, (r["t_c"], t_c)
    assert abs(r["e_n"] - 1.0) <= 1e-3, r["e_n"]


def test_hertz_lammps_convention():
    """LAMMPS gran/hertz/history scales by sqrt(delta R_eff), R_eff = 1/4 for unit spheres,
    i.e. sqrt(delta)/2: k_n(hertz_lammps) = 2 k_n(hertz) is the same grain."""
    k_n = 2e5
    t_c = hertz_contact_time(k_n, 0.5, 1.0)
    a = collide(model="hertz", k_n=k_n, gamma_n=0.0, dt=t_c / 200)
    b = collide(model="hertz_lammps", k_n=2 * k_n, gamma_n=0.0, dt=t_c / 200)
    # tolerance: same t_c and e_n to 1e-9 relative
    assert rel(b["t_c"], a["t_c"]) <= 1e-9 and rel(b["e_n"], a["e_n"]) <= 1e-9, (a, b)
    # and the same k_n is a different (softer) grain: t_c longer by 2^(2/5) = 1.32
    c = collide(model="hertz_lammps", k_n=k_n, gamma_n=0.0, dt=t_c / 200)
    assert rel(c["t_c"] / a["t_c"], 2 ** 0.4) <= 1e-3, c["t_c"] / a["t_c"]


# ---------------------------------------------------------------- oblique impacts
MU = 0.5
K_N = 2e5
T_C_WALL = math.pi / math.sqrt(K_N)  # undamped, m_eff = 1


def oblique(psi, gamma_n=0.0, mu=MU, **kw):
    """Sphere on the wall, v_n = 1, v_t = psi, no spin; k_t = 2/7 k_n, gamma_t = 0."""
    return collide(k_n=K_N, gamma_n=gamma_n, k_t=2.0 / 7.0 * K_N, gamma_t=0.0, mu=mu, v_normal=1.0,
                   v_tangential=psi, wall=True, dt=T_C_WALL / 200, **kw)


def sliding_prediction(psi, e_n, mu=MU):
    """Gross sliding over the whole contact: tangential impulse mu (1 + e_n) m v_n;
    the contact point (reduced mass m/3.5 for a solid sphere) changes by 3.5 times that."""
    e_t = 3.5 * mu * (1 + e_n) / psi - 1.0
    angle = math.degrees(math.atan((psi - mu * (1 + e_n)) / e_n))
    return e_t, angle


@pytest.mark.parametrize("psi", [0.5, 1.0, 1.5])
def test_oblique_sticking_reverses_tangential_velocity(psi):
    """Elastic (gamma_n = 0), k_t = 2/7 k_n: the tangential mode (mass m/3.5) has the same
    frequency as the normal one, so a contact that never reaches the Coulomb cap ends
    with s_t = 0 and the contact-point velocity exactly reversed: e_t = 1.
    Sticking iff (2/7) v_t/v_n <= mu, i.e. psi <= 1.75 for mu = 0.5."""
    assert 2.0 / 7.0 * psi <= MU
    r = oblique(psi)
    # tolerance: e_t = 1 within 2e-3; e_n = 1 within 1e-3 (elastic)
    assert abs(r["e_t"] - 1.0) <= 2e-3, r["e_t"]
    assert abs(r["e_n"] - 1.0) <= 1e-3, r["e_n"]


@pytest.mark.parametrize("gamma_n", [0.0, 50.0])
def test_oblique_gross_sliding(gamma_n):
    """psi = v_t/v_n = 10 >> 3.5 mu (1 + e_n) (<= 3.5): sliding during the whole contact.
    For gamma_n = 50 the dashpot makes F_n slightly tensile before separation and the cap
    uses |F_n|, which adds ~0.2% to the friction impulse: well inside the tolerance."""
    psi = 10.0
    r = oblique(psi, gamma_n=gamma_n)
    _, e_closed = hooke_closed_form(K_N, gamma_n, 1.0)
    # tolerance: measured e_n matches the closed form to 1e-3 (relative)
    assert rel(r["e_n"], e_closed) <= 1e-3, (r["e_n"], e_closed)
    assert psi > 3.5 * MU * (1 + r["e_n"]) * 2
    e_t, angle = sliding_prediction(psi, r["e_n"])
    # tolerance: e_t within 1e-2 (absolute), rebound angle within 0.5 degree
    assert abs(r["e_t"] - e_t) <= 1e-2, (r["e_t"], e_t)
    assert abs(r["rebound_angle"] - angle) <= 0.5, (r["rebound_angle"], angle)


@pytest.mark.parametrize("gamma_n", [0.0, 50.0])
def test_oblique_tangential_restitution_decreases_with_incidence(gamma_n):
    """Chung & Ooi (2011) style sweep: e_t falls from the sticking value (about 1) through
    partial and gross sliding towards -1 as the incidence v_t/v_n grows."""
    psis = [0.5, 1.5, 2.5, 4.0, 7.0, 15.0]
    e_t = np.array([oblique(p, gamma_n=gamma_n)["e_t"] for p in psis])
    # first angle sticking (e_t > 0.98), last deep in gross sliding (e_t < -0.7)
    assert e_t[0] > 0.98 and e_t[-1] < -0.7, e_t
    # monotone: each step decreases e_t; the elastic sticking plateau is flat (e_t = 1 to
    # ~1e-7), so allow +1e-6 there, beyond it a strict decrease of at least 1e-2
    diffs = np.diff(e_t)
    assert np.all(diffs < 1e-6), e_t
    assert np.all(diffs[1:] < -1e-2), e_t
    if gamma_n == 0.0:
        # elastic: for psi >= 1.75 sliding starts at impact and lasts the whole contact,
        # so the gross-sliding formula holds on every angle past the plateau (to 1e-3)
        for p, et in zip(psis, e_t):
            if p >= 1.75:
                assert abs(et - sliding_prediction(p, 1.0)[0]) <= 1e-3, (p, et)


@pytest.mark.parametrize("k_n,gamma_n", HOOKE_CASES)
def test_window_edges_second_order_at_any_step_fraction(k_n, gamma_n):
    """contact_edges="window": e_n and t_c within 1e-3 at a non-integer t_c/dt = 50.5
    (where the sampled default is first order) and shrinking ~4x per halving of dt."""
    e1, t1 = _hooke_errors(k_n, gamma_n, 0.5, 50.5, contact_edges="window")
    e2, t2 = _hooke_errors(k_n, gamma_n, 0.5, 101.0, contact_edges="window")
    # tolerance: relative error <= 1e-3 at dt = t_c/50.5 (float64)
    assert e1 <= 1e-3 and t1 <= 1e-3, (e1, t1)
    # second order: halving dt divides the error by > 3
    assert e1 / e2 > 3.0 and t1 / t2 > 3.0, (e1, e2, t1, t2)


def test_window_edges_integrate_a_new_contact_slip_from_its_start():
    """contact_edges="window": a contact that begins inside a step integrates only the
    part of that step since it began into its tangential spring (`contact.slip_time`).
    A full step there leaves an O(dt) offset in the spring for the whole contact, a
    first-order error in the tangential impulse: measured at 45 degrees (mu = 0.3,
    gamma_n = 50, sphere on the wall, dt = t_0/200) 0.118 degrees of rebound angle before,
    0.008 after, against dt = t_0/3200."""
    t0 = math.pi / math.sqrt(K_N)  # undamped, m_eff = 1
    a = math.radians(45.0)
    kw = dict(k_n=K_N, gamma_n=50.0, k_t=2.0 / 7.0 * K_N, gamma_t=0.0, mu=0.3, v_normal=math.cos(a),
              v_tangential=math.sin(a), wall=True, contact_edges="window")
    ref = collide(dt=t0 / 3200, **kw)["rebound_angle"]
    coarse = collide(dt=t0 / 200, **kw)["rebound_angle"]
    # tolerance: 0.02 degrees at t_0/200 (a sixth of the first-order error it replaces)
    assert abs(coarse - ref) <= 0.02, (coarse, ref)


def test_head_on_impacts_rebound_along_the_normal():
    """A head-on impact rebounds at 0 deg with no tangential observables, whatever
    round-off the normal leaves (here |v_t|^2 ~ 1e-30 of |v|^2 from n = d/|d|, which gave
    -45 deg before); a tangential speed of 1e-6 v_n is still measured (rebound angle
    atan(vt_ratio 1e-6 / e_n) of ~6e-5 deg)."""
    res = collide(model="hertz_lammps", v_normal=10.0, dt=1.54351e-5)
    assert res["rebound_angle"] == 0.0 and res["vt_ratio"] is None and res["e_t"] is None, res
    res = collide(model="hooke", v_normal=1.0, v_tangential=1e-6, dt=1e-4)
    assert res["vt_ratio"] is not None and res["rebound_angle"] > 0
    want = math.degrees(math.atan2(res["vt_ratio"] * 1e-6, res["e_n"]))
    assert res["rebound_angle"] == pytest.approx(want, rel=1e-6)


def test_measure_reads_compensated_positions():
    """`measure` takes contact entry, exit and the overlap from the exact positions
    (stored position + `position_residual`): the oblique impact moved 40 d along its
    normal, in compensated float32, against the same impact in float64. Measured: t_c
    4.4e-6 and max_overlap 2.5e-5 relative (3.5e-4 and 2.7e-4 when the residual was
    ignored: a float32 rounding of 41 d is ~2e-6 d, 4e-4 of this overlap)."""
    import jax
    import jax.numpy as jnp

    import jaxdem as jd
    from jaxdem.scenes.collision import measure

    col = collision_setup(k_n=2e5, gamma_n=50.0, mu=0.5, v_normal=1.0, v_tangential=0.5, contact_edges="window",
                          tangential_damping=False)
    s = col.state
    moved = np.asarray(s.position) + np.array([40.0, 0.0, 0.0])

    def start(scene, params, dtype):  # init_state keeps a compensated scene's rounding as the residual
        return jd.init_state(scene, params, moved, np.asarray(s.radius), velocity=np.asarray(s.velocity),
                             angular_velocity=np.asarray(s.angular_velocity), overlap_tolerance=0.0, dtype=dtype)

    ref = measure(col, state=start(col.scene, col.params, jnp.float64))
    scene = col.scene.replace(compensated_positions=True)
    params = jax.tree.map(lambda a: a.astype(jnp.float32), col.params)
    low = start(scene, params, jnp.float32)
    assert low.position_residual is not None
    out = measure(col._replace(scene=scene, params=params), state=low)
    # tolerances: 4x the measured errors, 20x and 3x below those of ignoring the residual
    assert rel(float(out["t_c"]), float(ref["t_c"])) < 2e-5, (out["t_c"], ref["t_c"])
    assert rel(float(out["max_overlap"]), float(ref["max_overlap"])) < 1e-4, (out["max_overlap"], ref["max_overlap"])
