"""Frictional contacts against rigid-body closed forms (PHYSICS.md units: d = 1, m = 1,
g = 1, tau = sqrt(d/g); float64 via tests/conftest.py).

Solid sphere, I = (2/5) m R^2, on a flat wall with Coulomb friction mu:
- incline angle th, starting at rest: rolls without slip iff tan(th) <= (7/2) mu, with
  a = (5/7) g sin(th); otherwise slides with a = g (sin th - mu cos th);
- launched sliding at v0 without spin on a horizontal wall: friction -mu m g slows the
  centre and spins the sphere up until the contact point stops, at v = (5/7) v0 for any mu,
  after t = 2 v0 / (7 mu g).
The contact-point velocity is v - R w x n (n the wall normal): zero when rolling.
"""
import math

import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd

R = 0.5
K_N = 2e5
DT = 1e-4
WALL_SCENE = jd.Scene(box=(100.0, 100.0, 100.0), boundary="free", walls=(jd.PlaneWall((0.0, 0.0, 1.0)),),
                      neighbor_method="all_pairs")
Z_HAT = jnp.array([0.0, 0.0, 1.0])


def contact_point_velocity(s):
    return s.velocity[0] - R * jnp.cross(s.angular_velocity[0], Z_HAT)


def observe_sphere(s):
    return s.velocity[0], contact_point_velocity(s), s.position[0]


def resting_sphere(th, mu, gamma_t):
    """Sphere at rest on the wall with the static overlap m g cos(th) / k_n."""
    gravity = (math.sin(th), 0.0, -math.cos(th))
    params = jd.make_params(WALL_SCENE, k_n=K_N, gamma_n=50.0, gamma_t=gamma_t, mu=mu, dt=DT, gravity=gravity)
    overlap = 1.0 * math.cos(th) / K_N
    state = jd.init_state(WALL_SCENE, params, np.array([[0.0, 0.0, R - overlap]]), R)
    return params, state


@pytest.mark.parametrize("gamma_t", [0.0, 50.0])
def test_incline_rolls_without_slip(gamma_t):
    th, mu = math.radians(20.0), 0.5
    assert math.tan(th) < 3.5 * mu
    params, state = resting_sphere(th, mu, gamma_t)
    n = 15000
    _, (v, c, x) = jd.rollout(WALL_SCENE, params, state, n, observe=observe_sphere)
    v, c, x = (np.asarray(a) for a in (v, c, x))
    t = DT * np.arange(1, n + 1)
    late = t > 0.1  # after a short transient (tangential spring loading, 0.1 tau = 1000 steps)
    a = np.polyfit(t[late], v[late, 0], 1)[0]
    a_roll = 5.0 / 7.0 * math.sin(th)
    # tolerance: acceleration within 1e-2 relative of (5/7) g sin(th)
    assert abs(a / a_roll - 1.0) <= 1e-2, (a, a_roll)
    # rolling: contact-point velocity ~0 compared with the centre velocity reached
    # (tolerance 1e-2 v_x(end); without tangential damping the history spring keeps
    # oscillating at ~1e-3 amplitude)
    assert np.max(np.abs(c[late, 0])) <= 1e-2 * v[-1, 0], (np.max(np.abs(c[late, 0])), v[-1, 0])
    # and the sphere stays on the wall (static overlap kept to 1e-9 d)
    assert np.max(np.abs(x[:, 2] - x[0, 2])) <= 1e-9


@pytest.mark.parametrize("th_deg,mu", [(30.0, 0.1), (10.0, 0.05)])
def test_incline_slides(th_deg, mu):
    """tan(30 deg) = 0.577 > 0.35 and tan(10 deg) = 0.1763 > 0.175 (just above the threshold)."""
    th = math.radians(th_deg)
    assert math.tan(th) > 3.5 * mu
    params, state = resting_sphere(th, mu, 0.0)
    n = 15000
    _, (v, c, _) = jd.rollout(WALL_SCENE, params, state, n, observe=observe_sphere)
    v, c = np.asarray(v), np.asarray(c)
    t = DT * np.arange(1, n + 1)
    late = t > 0.1
    a = np.polyfit(t[late], v[late, 0], 1)[0]
    a_slide = math.sin(th) - mu * math.cos(th)
    # tolerance: within 1e-2 relative of g (sin th - mu cos th); for 10 deg the rolling
    # value (5/7) sin th is only 0.3% away, so also demand the slip grows
    assert abs(a / a_slide - 1.0) <= 1e-2, (a, a_slide)
    slip_rate = np.polyfit(t[late], c[late, 0], 1)[0]
    a_spin = 2.5 * mu * math.cos(th)  # R dw/dt = (5/2) mu g cos th
    # tolerance: contact-point acceleration a - R dw/dt within 2e-2 relative
    assert abs(slip_rate / (a_slide - a_spin) - 1.0) <= 2e-2, (slip_rate, a_slide - a_spin)


@pytest.mark.parametrize("mu", [0.1, 0.5])
def test_sliding_sphere_reaches_rolling(mu):
    v0 = 1.0
    params = jd.make_params(WALL_SCENE, k_n=K_N, gamma_n=50.0, gamma_t=50.0, mu=mu, dt=DT,
                            gravity=(0.0, 0.0, -1.0))
    state = jd.init_state(WALL_SCENE, params, np.array([[0.0, 0.0, R - 1.0 / K_N]]), R,
                          velocity=np.array([[v0, 0.0, 0.0]]))
    t_roll = 2.0 * v0 / (7.0 * mu)
    n = int(1.5 * t_roll / DT)
    _, (v, c, _) = jd.rollout(WALL_SCENE, params, state, n, observe=observe_sphere)
    v, c = np.asarray(v), np.asarray(c)
    t = DT * np.arange(1, n + 1)
    late = t > 1.2 * t_roll
    # tolerance: final centre velocity within 1e-2 relative of (5/7) v0, for both mu
    assert abs(v[late, 0].mean() / (5.0 / 7.0 * v0) - 1.0) <= 1e-2, v[late, 0].mean()
    # rolling without slip afterwards (|c| <= 1e-3 v0)
    assert np.max(np.abs(c[late])) <= 1e-3 * v0
    # the slip stops at t = 2 v0/(7 mu g) (tolerance 2% of t_roll)
    t_stop = t[np.argmax(np.abs(c[:, 0]) < 1e-3 * v0)]
    assert abs(t_stop / t_roll - 1.0) <= 2e-2, (t_stop, t_roll)


def test_history_resets_when_contact_breaks():
    """Two spheres slide past each other (grazing, mu = 0.1): after separation the slot of
    the partner still exists (distance < cutoff) and its history is exactly zero. Then the
    velocities are reversed so that the same pair touches again in the same slot: the new
    contact must start from zero history, i.e. follow a fresh simulation of the same
    positions and velocities to round-off."""
    k_n = 1e4
    scene = jd.Scene(box=(50.0, 50.0, 50.0), boundary="free", neighbor_method="all_pairs", skin=0.5)
    dt = math.pi / math.sqrt(2 * k_n) / 50
    params = jd.make_params(scene, k_n=k_n, gamma_n=20.0, gamma_t=0.0, mu=0.1, dt=dt, gravity=(0.0, 0.0, 0.0))
    x = np.array([[0.0, 0.0, 0.0], [-1.2, 0.8, 0.0]])
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    state = jd.init_state(scene, params, x, 0.5, velocity=v)

    def observe(s):
        d = s.position[0] - s.position[1]
        return jnp.sqrt(jnp.sum(d * d)), s.history[0], s.neighbor.idx[0]

    n1 = int(0.8 / dt)
    mid, (r, hist, idx) = jd.rollout(scene, params, state, n1, observe=observe)
    r, hist, idx = np.asarray(r), np.asarray(hist), np.asarray(idx)
    touching = r < 1.0
    assert touching.any() and not touching[-1]
    first, last = np.argmax(touching), len(touching) - 1 - np.argmax(touching[::-1])
    assert np.all(touching[first:last + 1])  # one contact
    slot = np.argmax(idx[last] == 1)
    assert np.all(idx[:, slot] == 1)  # partner stays in the same slot throughout
    # the contact slid and loaded the spring: non-zero history while touching
    assert np.max(np.abs(hist[first:last + 1, slot])) > 1e-6
    # after separation (still listed: r < cutoff 1.5): history exactly zero
    assert np.all(r[last + 1:] < scene.cutoff)
    assert np.all(hist[last + 1:, slot] == 0.0)

    # second contact in the same slot
    back = mid.replace(velocity=-mid.velocity, angular_velocity=-mid.angular_velocity)
    fresh = jd.init_state(scene, params, np.asarray(back.position), 0.5, velocity=np.asarray(back.velocity),
                          angular_velocity=np.asarray(back.angular_velocity))
    n2 = int(0.4 / dt)
    _, (r2, h2, idx2) = jd.rollout(scene, params, back, n2, observe=observe)
    _, (r3, h3, idx3) = jd.rollout(scene, params, fresh, n2, observe=observe)
    r2, h2, r3, h3 = (np.asarray(a) for a in (r2, h2, r3, h3))
    assert np.any(r2 < 1.0)  # they touch again
    assert np.all(np.asarray(idx2)[:, slot] == 1)
    k3 = int(np.argmax(np.asarray(idx3)[0] == 1))
    # tolerance: continued and fresh runs agree to 1e-12 (history in d, distance in d)
    assert np.max(np.abs(h2[:, slot] - h3[:, k3])) <= 1e-12
    assert np.max(np.abs(r2 - r3)) <= 1e-12
    assert np.max(np.abs(h2[:, slot])) > 1e-6  # the second contact did load the spring
