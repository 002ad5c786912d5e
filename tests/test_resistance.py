"""Rolling and twisting resistance (contact slots `rolling`, `twisting`; float64 via
conftest.py). Units: d = 1, m = 1, g = 1; a unit sphere (R = 1/2, m = 1, I = 2/5 m R^2
= 0.1) on the wall z = 0, k_n = 2e5, gamma_n = 50, mu = 0.5, dt = 1e-4.

Closed forms: a sphere rolling without slip on a flat wall with the rolling cap
mobilised, resisting torque mu_roll m g R, decelerates at a = (5/7) mu_roll g
(m a = f, I a/R = -f R - mu_roll m g R). A sphere on an incline of angle theta stays at
rest under rolling resistance while tan(theta) <= mu_roll (friction m g sin(theta)
balanced by the torque it can take, mu_roll m g cos(theta) R); without it, it rolls
with a = (5/7) g sin(theta). A sphere spinning about the wall normal feels no
tangential force (its contact point does not move); SDS twisting's capped torque
mu_twist m g stops it at the rate mu_twist m g / I.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import io
from jaxdem.engine import integrate

from test_engine import count_eqns

ROLL = dict(k_roll=1e4, gamma_roll=0.0, mu_roll=0.1)
TWIST = dict(k_twist=10.0, gamma_twist=1.0, mu_twist=0.05)


def sphere_on_wall(rolling=None, twisting=None, gravity=(0.0, 0.0, -1.0), velocity=(0.0, 0.0, 0.0),
                   spin=(0.0, 0.0, 0.0), gamma_t=0.0, **kw):
    scene = jd.Scene(box=(50.0, 50.0, 50.0), boundary="free", walls=(jd.PlaneWall(),), neighbor_method="all_pairs",
                     rolling=rolling, twisting=twisting, tangential_damping=gamma_t > 0)
    params = jd.make_params(scene, k_n=2e5, gamma_n=50.0, mu=0.5, gamma_t=gamma_t, gravity=gravity, **kw)
    g_n = -gravity[2]
    state = jd.init_state(scene, params, np.array([[0.0, 0.0, 0.5 - g_n / 2e5]]), 0.5, velocity=[velocity],
                          angular_velocity=[spin])
    return scene, params, state


def test_rolling_sphere_decelerates_at_five_sevenths_mu_roll_g():
    """v = 1, w R = v: 5 tau of rolling, fit of v_x(t) over the last 4.5 tau (measured
    relative error 3e-5); without rolling resistance it rolls on (a = 0 to round-off)."""
    for rolling in ("sds", None):
        scene, params, state = sphere_on_wall(rolling, velocity=(1.0, 0.0, 0.0), spin=(0.0, 2.0, 0.0),
                                              **(ROLL if rolling else {}))
        _, obs = jd.rollout(scene, params, state, 50_000, observe=lambda s: s.velocity[0, 0], observe_every=1000)
        t = 0.1 * np.arange(1, 51)
        a = np.polyfit(t[5:], np.asarray(obs)[5:], 1)[0]
        if rolling:
            # tolerance: relative error <= 1e-2 against (5/7) mu_roll g
            assert abs(-a / (5.0 / 7.0 * ROLL["mu_roll"]) - 1.0) <= 1e-2, a
        else:
            assert abs(a) < 1e-9, a


def test_sphere_on_incline_stays_at_rest_only_with_rolling_resistance():
    """tan(theta) = 0.05 < mu_roll = 0.1: after 2 tau the sphere has moved < 1e-4 d with
    rolling resistance; without, it rolled (5/7) g sin(theta) t^2 / 2 = 0.071 d (2%)."""
    th = math.atan(0.05)
    g = (math.sin(th), 0.0, -math.cos(th))
    moved = {}
    for rolling in ("sds", None):
        scene, params, state = sphere_on_wall(rolling, gravity=g, **(ROLL if rolling else {}))
        final, _ = jd.rollout(scene, params, state, 20_000)
        moved[rolling] = float(final.position[0, 0] - state.position[0, 0])
    assert abs(moved["sds"]) < 1e-4, moved
    expected = 0.5 * 5.0 / 7.0 * math.sin(th) * 2.0 ** 2
    assert abs(moved[None] / expected - 1.0) <= 2e-2, (moved, expected)


@pytest.mark.parametrize("twisting", ["sds", "marshall"])
def test_spinning_sphere_stops_only_with_twisting_resistance(twisting):
    """w_z = 2 rad/tau about the wall normal; the capped torque M_c decelerates the spin
    at M_c / I until it stops. SDS: M_c = mu_twist m g, 0.5 rad/tau^2; its damped spring
    then holds it (|w_z| < 1e-3 at 8 tau). Marshall (g = 20): M_c = (2/3) mu a m g with
    the contact radius a = sqrt(overlap R), 0.471 rad/tau^2; its spring (k_t a^2 / 2)
    is damped only by gamma_t a^2 / 2, so after stopping the grain keeps the elastic
    twist oscillation of amplitude M_c / sqrt(k I) = 0.124 rad/tau (bounded here by
    0.13). Rates checked at 1 tau to 5e-3. Without twisting resistance the spin never
    changes."""
    g = 1.0 if twisting == "sds" else 20.0
    extra = TWIST if twisting == "sds" else {}
    a = math.sqrt(g / 2e5 * 0.5)
    rate = TWIST["mu_twist"] * g / 0.1 if twisting == "sds" else (2.0 / 3.0) * 0.5 * a * g / 0.1
    for model in (twisting, None):
        kw = dict(extra) if model else {}
        scene, params, state = sphere_on_wall(twisting=model, gravity=(0.0, 0.0, -g), spin=(0.0, 0.0, 2.0), **kw)
        _, obs = jd.rollout(scene, params, state, 80_000, observe=lambda s: s.angular_velocity[0, 2],
                            observe_every=1000)
        w = np.asarray(obs)
        if model is None:
            assert np.all(w == 2.0), w
            continue
        assert abs(w[9] - (2.0 - rate * 1.0)) <= 5e-3, (w[9], 2.0 - rate)
        if twisting == "sds":
            assert abs(w[-1]) < 1e-3, w[-1]
        else:
            k = 0.5 * (2.0 / 7.0) * 2e5 * a * a
            residual = (2.0 / 3.0) * 0.5 * a * g / math.sqrt(k * 0.1)
            assert residual < 0.13 and np.max(np.abs(w[-30:])) <= 0.13, np.abs(w[-30:]).max()


def test_rolling_gradients_match_finite_differences():
    """d (v_x + w_y) / d p after 0.3 tau of a rolling sphere equals central differences
    (relative step 1e-6; rtol 1e-4, float64): mu_roll with the cap mobilised (reached
    within a step), k_roll and gamma_roll below the cap (mu_roll = 10: the rolling
    spring rocks the sphere). Gradients of a sphere at rest (zero rolling velocity,
    rolling and twisting on) are finite."""
    for params_kw, names in ((dict(ROLL, gamma_roll=5.0), ("mu_roll",)),
                             (dict(k_roll=1e2, gamma_roll=5.0, mu_roll=10.0), ("k_roll", "gamma_roll"))):
        scene, params, state = sphere_on_wall("sds", velocity=(1.0, 0.0, 0.0), spin=(0.0, 2.0, 0.0), **params_kw)

        def observable(p):
            final, _ = jd.rollout(scene, p, state, 3000)
            return final.velocity[0, 0] + final.angular_velocity[0, 1]

        f = jax.jit(observable)
        g = jax.jit(jax.grad(observable))(params)
        for name in names:
            value = getattr(params.rolling, name)
            h = 1e-6 * float(value)
            shifted = lambda d: params.replace(rolling=params.rolling.__class__(**{**vars(params.rolling),
                                                                                   name: value + d}))
            fd = (float(f(shifted(h))) - float(f(shifted(-h)))) / (2 * h)
            assert abs(fd) > 1e-6, (name, fd)  # the observable does depend on it
            np.testing.assert_allclose(float(getattr(g.rolling, name)), fd, rtol=1e-4, err_msg=name)
    scene0, params0, state0 = sphere_on_wall("sds", twisting="sds", **ROLL, **TWIST)

    def at_rest(p):
        final, _ = jd.rollout(scene0, p, state0, 200)
        return final.velocity.sum() + final.angular_velocity.sum()

    g0 = jax.grad(at_rest)(params0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(g0))


def test_pair_rolling_and_twisting_conserve_angular_momentum():
    """Two spheres in contact (no gravity, no damping) with random spins: the rolling and
    twisting torques on i and j are opposite couples, so spin plus orbital angular
    momentum is conserved (to 1e-10 relative) while they act (both springs loaded).
    mu = 0 leaves them alone: a tangential force's torques miss the orbital torque by
    overlap x F_t (the contact point sits at R_i, not r/2), as in LAMMPS."""
    scene = jd.Scene(box=(50.0, 50.0, 50.0), boundary="free", neighbor_method="all_pairs", rolling="sds",
                     twisting="sds", integrator="lammps")
    params = jd.make_params(scene, k_n=2e5, gamma_n=0.0, mu=0.0, gravity=(0.0, 0.0, 0.0), k_roll=1e3,
                            gamma_roll=0.0, mu_roll=0.3, k_twist=5.0, gamma_twist=0.0, mu_twist=0.05)
    rng = np.random.default_rng(3)
    state = jd.init_state(scene, params, np.array([[0.0, 0.0, 0.0], [0.999, 0.0, 0.0]]), 0.5,
                          velocity=np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]]),
                          angular_velocity=rng.normal(0, 2.0, (2, 3)))

    def angular_momentum(s):
        spin = 0.1 * jnp.sum(s.angular_velocity, axis=0)
        orbit = jnp.sum(jnp.cross(s.position, s.mass[:, None] * s.velocity), axis=0)
        return spin + orbit

    final, (L, hist) = jd.rollout(scene, params, state, 400, observe=lambda s: (angular_momentum(s),
                                                                                 jnp.abs(s.history).max(axis=(0, 1))))
    L0 = np.asarray(angular_momentum(state))
    assert np.max(np.abs(np.asarray(L) - L0)) <= 1e-10 * np.linalg.norm(L0), (L0, np.asarray(L)[-1])
    h = np.asarray(hist).max(axis=0)
    assert h[3:6].max() > 0 and h[6] > 0, h  # rolling (3:6, in the tangent plane) and twisting (6) loaded


def test_resistance_slots_add_state_parameters_and_code_only_when_used():
    base = dict(box=(5.0, 5.0, 5.0), boundary="periodic_xy", walls=(jd.PlaneWall(),))
    x = np.array([[1.0, 1.0, 0.5], [2.0, 1.0, 0.5], [1.5, 1.0, 1.4]])
    out = {}
    for name, kw, extra in (("plain", {}, {}), ("rolling", dict(rolling="sds"), ROLL),
                            ("both", dict(rolling="sds", twisting="sds"), {**ROLL, **TWIST})):
        scene = jd.Scene(**base, **kw)
        params = jd.make_params(scene, **extra)
        state = jd.init_state(scene, params, x, 0.5)
        n_ops = count_eqns(jax.make_jaxpr(lambda p, st: integrate.kick(scene, p, st))(params, state).jaxpr)
        out[name] = (params, state, n_ops)
    assert out["plain"][0].rolling is None and out["plain"][0].twisting is None
    assert [o[1].history.shape[-1] for o in out.values()] == [3, 6, 7]
    assert [o[1].wall_history.shape[-1] for o in out.values()] == [3, 6, 7]
    assert out["plain"][2] < out["rolling"][2] < out["both"][2], [o[2] for o in out.values()]
    # parameters are asked for exactly where a sub-model needs them
    with pytest.raises(ValueError, match="k_roll, gamma_roll, mu_roll: required by rolling='sds'"):
        jd.make_params(jd.Scene(**base, rolling="sds"))
    with pytest.raises(ValueError, match="k_roll: not a parameter"):
        jd.make_params(jd.Scene(**base), k_roll=1.0)
    with pytest.raises(ValueError, match="mu_roll must be >= 0"):
        jd.make_params(jd.Scene(**base, rolling="sds"), **dict(ROLL, mu_roll=-1.0))
    with pytest.raises(ValueError, match="rolling='sds' needs friction=True"):
        jd.Scene(**base, friction=False, rolling="sds")


def test_resistance_parameters_and_history_survive_a_run_file(tmp_path):
    scene = jd.Scene(box=(5.0, 5.0, 5.0), boundary="periodic_xy", walls=(jd.PlaneWall(),), rolling="sds",
                     twisting="marshall")
    params = jd.make_params(scene, **ROLL)
    back = io.params_from_json(io.params_to_json(params))
    assert jax.tree.structure(back) == jax.tree.structure(params)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(params)))
    x = np.array([[1.0, 1.0, 0.5], [1.99, 1.0, 0.5]])
    state = jd.init_state(scene, params, x, 0.5, angular_velocity=[[0.0, 3.0, 1.0], [0.0, 0.0, 0.0]])
    state, _ = jd.rollout(scene, params, state, 10)  # both springs loaded, still in contact
    assert np.any(np.asarray(state.history)[..., 3:] != 0)
    path = str(tmp_path / "r.h5")
    with io.RunFile(path, scene, params) as f:
        f.write_checkpoint(state)
    scene2, params2, state2 = io.load_checkpoint(path)
    assert scene2 == scene and scene2.contact == scene.contact
    np.testing.assert_array_equal(np.asarray(state2.history), np.asarray(state.history))
    np.testing.assert_array_equal(np.asarray(state2.wall_history), np.asarray(state.wall_history))


def test_cli_resistance_options(capsys):
    """--rolling/--twisting with their parameters reach the scene; a parameter without
    its sub-model, a sub-model without its parameters, or one with --frictionless is a
    one-line error (exit 2) before any work."""
    import json

    from jaxdem.app.cli import main
    for argv, message in ((["collide", "--rolling", "sds"], "--rolling sds needs --k-roll, --gamma-roll, --mu-roll"),
                          (["collide", "--k-roll", "1"], "--k-roll needs --rolling sds"),
                          (["collide", "--twisting", "marshall", "--k-twist", "1"], "--k-twist needs --twisting sds"),
                          (["collide", "--frictionless", "--twisting", "marshall"], "--twisting needs friction")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
    common = ["collide", "--wall", "--v-tangential", "0.3", "--omega", "-2", "--json"]
    spins = []
    for extra in ([], ["--rolling", "sds", "--k-roll", "1e4", "--gamma-roll", "0", "--mu-roll", "0.5"]):
        assert main(common + extra) == 0
        spins.append(json.loads(capsys.readouterr().out.strip().splitlines()[-1])["spin_out"])
    assert spins[0] != spins[1], spins  # rolling resistance acted on the impact's spin
