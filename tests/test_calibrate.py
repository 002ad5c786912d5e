"""Calibration by gradients through binary collisions (calibrate/; float64 via conftest.py).

Hookean closed form (m_eff = 1/2 for two unit spheres, 1 on a wall):
    w = sqrt(k_n/m_eff - gamma_n^2/4),  t_c = pi/w,  e_n = exp(-gamma_n t_c/2)
    => gamma_n(e_n) = 2 sqrt(k_n/m_eff) |ln e| / sqrt(ln^2 e + pi^2).
Held-out data come from the engine at other settings (LAMMPS's integrator, plain
sampled contact edges, 5x finer time steps) than the fit uses (extrapolated, window).
"""
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from calibrate import collisions as C
from calibrate import fitting as F
from calibrate.collisions import CollisionModel
from calibrate.setup import ImpactSetup
from calibrate.space import ParameterSpace
from calibrate.targets import ObliqueImpacts, Restitution, TargetError
from jaxdem.app.cli import main

K_N, GAMMA_N = 2e5, 50.0


def gamma_closed(e, k_n=K_N, m_eff=0.5):
    log_e = abs(math.log(e))
    return 2.0 * math.sqrt(k_n / m_eff) * log_e / math.sqrt(log_e ** 2 + math.pi ** 2)


def t_c_closed(k_n, gamma_n, m_eff=0.5):
    return math.pi / math.sqrt(k_n / m_eff - gamma_n ** 2 / 4.0)


def held_out(targets, setup, truth):
    """The targets' table re-measured by the engine at `truth` with LAMMPS's integrator,
    sampled contact edges and 1000 steps per contact: (simulated observables per row)."""
    other = ImpactSetup(**{**setup.__dict__, "integrator": "lammps", "contact_edges": "sampled",
                           "steps_per_contact": 1000})
    return CollisionModel(targets, other, truth).simulated(truth)


def _as_jnp(material):
    return {k: jnp.float64(v) for k, v in material.items()}


# ---------------------------------------------------------------- targets
def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


RESTITUTION_BAD = [
    ("e_n\n0.5\n", "missing column 'v_normal'"),
    ("v_normal,e_n\n1.0,abc\n", "line 2, row 1, column 'e_n': 'abc' is not a number"),
    ("v_normal,e_n\n1.0,0.5\n2.0,nan\n", "line 3, row 2, column 'e_n': 'nan' is not a finite number"),
    ("v_normal,e_n\n1.0,inf\n", "column 'e_n': 'inf' is not a finite number"),
    ("v_normal,e_n\n1.0,1.2\n", "row 1, column 'e_n': 1.2 is outside the valid range 0 < e_n <= 1"),
    ("v_normal,e_n\n1.0,0\n", "column 'e_n': 0.0 is outside the valid range 0 < e_n <= 1"),
    ("v_normal,e_n\n-1.0,0.5\n", "column 'v_normal': -1.0 is outside the valid range 0 < v_normal"),
    ("v_normal,e_n,t_c\n1.0,0.5,-3\n", "column 't_c': -3.0 is outside the valid range 0 < t_c"),
    ("v_normal,e_n,colour\n1.0,0.5,red\n", "unknown column 'colour'"),
    ("v_normal,e_n\n1.0,0.5,7\n", "line 2, row 1: 3 cells, the header has 2"),
    ("v_normal,e_n\n", "no data rows"),
    ("v_normal,e_n\n1.0,\n", "line 2, row 1, column 'e_n': empty (required)"),
]

IMPACTS_BAD = [
    ("incidence_deg\n10\n", "missing column 'rebound_angle_deg'"),
    ("incidence_deg,rebound_angle_deg\n90,80\n", "column 'incidence_deg': 90.0 is outside the valid range "
                                                 "0 <= incidence_deg < 90"),
    ("incidence_deg,rebound_angle_deg\n-5,3\n", "column 'incidence_deg': -5.0 is outside"),
    ("incidence_deg,rebound_angle_deg\n10,x\n", "line 2, row 1, column 'rebound_angle_deg': 'x' is not a number"),
    ("incidence_deg,rebound_angle_deg,sigma\n10,5,0\n", "column 'sigma': 0.0 is outside the valid range 0 < sigma"),
    ("incidence_deg,rebound_angle_deg,vt_ratio\n0,0,0.5\n", "row 1, column 'vt_ratio': undefined for a head-on"),
    ("incidence_deg,rebound_angle_deg\n10,5\n20,-inf\n", "line 3, row 2, column 'rebound_angle_deg': '-inf'"),
]


@pytest.mark.parametrize("text,message", RESTITUTION_BAD)
def test_bad_restitution_csv_is_refused_naming_row_and_column(tmp_path, text, message):
    path = _write(tmp_path, "restitution.csv", text)
    with pytest.raises(TargetError) as err:
        Restitution.from_csv(path)
    assert message in str(err.value) and path in str(err.value), str(err.value)


@pytest.mark.parametrize("text,message", IMPACTS_BAD)
def test_bad_impacts_csv_is_refused_naming_row_and_column(tmp_path, text, message):
    path = _write(tmp_path, "impacts.csv", text)
    with pytest.raises(TargetError) as err:
        ObliqueImpacts.from_csv(path)
    assert message in str(err.value) and path in str(err.value), str(err.value)


def test_good_csv_reads_values_and_empty_optional_cells(tmp_path):
    path = _write(tmp_path, "r.csv", "v_normal, e_n, t_c\n0.5, 0.9, \n1.0, 0.85, 0.0051\n")
    t = Restitution.from_csv(path)
    np.testing.assert_array_equal(t.v_normal, [0.5, 1.0])
    assert np.isnan(t.t_c[0]) and t.t_c[1] == 0.0051


def test_fewer_measured_values_than_parameters_is_refused_before_simulating():
    t = Restitution(v_normal=[1.0], e_n=[0.5], source="one.csv")
    model = CollisionModel(t, ImpactSetup(), dict(k_n=K_N, gamma_n=GAMMA_N))
    with pytest.raises(ValueError, match=r"one.csv: 1 measured value\(s\) for 2 fitted parameters"):
        F.fit(model, ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N), ("k_n", "gamma_n")))


def test_parameter_space_refuses_bad_names_and_values():
    with pytest.raises(ValueError, match="fit: 'mu' is not a parameter"):
        ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N), ("mu",))
    with pytest.raises(ValueError, match="k_n must be > 0"):
        ParameterSpace(dict(k_n=-1.0, gamma_n=GAMMA_N), ("gamma_n",))
    with pytest.raises(ValueError, match="mu must be >= 0"):
        ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=0.3, mu=-0.1), ("mu",))


# ---------------------------------------------------------------- forward model
def test_restitution_model_matches_closed_form():
    """The loss's own simulation (window edges, dt = t_0/200): e_n within 1.1e-4 and t_c
    within 3e-5 (relative) of the closed form over e_n in [0.1, 0.99]; measured
    7.2e-5 / 2.4e-5 at e_n = 0.1, below 2e-5 elsewhere."""
    for e in (0.1, 0.5, 0.88, 0.99):
        g = gamma_closed(e)
        model = CollisionModel(Restitution(v_normal=[1.0], e_n=[e]), ImpactSetup(), dict(k_n=K_N, gamma_n=g))
        out = jax.jit(C.simulate)(model.rows, _as_jnp(dict(k_n=K_N, gamma_n=g)))
        assert bool(out["separated"][0])
        assert abs(float(out["e_n"][0]) / e - 1) <= 1.1e-4, (e, float(out["e_n"][0]))
        assert abs(float(out["t_c"][0]) / t_c_closed(K_N, g) - 1) <= 3e-5, (e, float(out["t_c"][0]))


def _grad_check(model, space, h=1e-5, rtol=1e-4):
    """jax.grad (reverse) and the forward-mode Jacobian (J^T r) of the loss in the
    optimiser's coordinates against central differences of the same loss."""
    x = space.init(jnp.float64)
    rows = model.rows
    g_rev = jax.jit(jax.grad(F._loss), static_argnums=2)(x, rows, space.fit)
    r, J, _ = F.jacobian(x, rows, space.fit)
    g_fwd = np.asarray(J).T @ np.asarray(r)
    for i, k in enumerate(space.fit):
        xp, xm = dict(x), dict(x)
        xp[k], xm[k] = x[k] + h, x[k] - h
        fd = (float(F.loss(xp, rows, space.fit)) - float(F.loss(xm, rows, space.fit))) / (2 * h)
        assert np.isfinite(float(g_rev[k])) and np.isfinite(g_fwd[i])
        np.testing.assert_allclose(float(g_rev[k]), fd, rtol=rtol, err_msg=k)
        np.testing.assert_allclose(g_fwd[i], fd, rtol=rtol, err_msg=k)
    frozen = [k for k in x if k not in space.fit]
    assert all(np.isfinite(float(g_rev[k])) for k in frozen)  # NaN-free everywhere


def test_restitution_loss_gradient_matches_finite_differences():
    """Hooke pair, e_n and t_c targets, away from the optimum (k_n, gamma_n both off)."""
    t = Restitution(v_normal=[0.5, 2.0], e_n=[0.6, 0.7], t_c=[0.006, np.nan])
    model = CollisionModel(t, ImpactSetup(), dict(k_n=K_N, gamma_n=GAMMA_N))
    _grad_check(model, ParameterSpace(dict(k_n=1.5e5, gamma_n=120.0), ("k_n", "gamma_n")))


def test_hertz_loss_gradient_matches_finite_differences():
    t = Restitution(v_normal=[0.3, 1.0, 3.0], e_n=[0.9, 0.85, 0.8], max_overlap=[np.nan, 0.01, np.nan])
    setup = ImpactSetup(model="hertz_lammps", wall=True)
    model = CollisionModel(t, setup, dict(k_n=K_N, gamma_n=GAMMA_N))
    _grad_check(model, ParameterSpace(dict(k_n=K_N, gamma_n=300.0), ("k_n", "gamma_n")))


def test_impacts_loss_gradient_matches_finite_differences_head_on_row_included():
    """The 0 degree row has zero tangential velocity (the Coulomb cap's 0/0 branch):
    the gradients stay finite and equal the finite differences."""
    t = ObliqueImpacts(incidence_deg=[0.0, 20.0, 50.0, 80.0], rebound_angle_deg=[0.0, 10.0, 45.0, 80.0],
                       vt_ratio=[np.nan, 0.4, 0.6, 0.9])
    setup = ImpactSetup(wall=True, friction=True)
    mat = dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=0.3, mu=0.4)
    model = CollisionModel(t, setup, mat)
    _grad_check(model, ParameterSpace(mat, ("mu", "k_t_ratio", "gamma_n")))


# ---------------------------------------------------------------- recoveries
@pytest.mark.parametrize("e", [0.1, 0.5, 0.88, 0.99])
def test_restitution_fit_recovers_closed_form_gamma_n(e):
    """gamma_n for k_n = 2e5 and a target e_n: within 1e-4 of the closed form, in at
    most 30 iterations, converged; k_n frozen bit for bit."""
    model = CollisionModel(Restitution(v_normal=[1.0], e_n=[e]), ImpactSetup(), dict(k_n=K_N, gamma_n=GAMMA_N))
    res = F.fit(model, ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N), ("gamma_n",)))
    assert res.converged and res.iterations <= 30, (res.reason, res.iterations)
    assert abs(res.fitted["gamma_n"] / gamma_closed(e) - 1) <= 1e-4, res.fitted
    assert res.endpoint["k_n"] == K_N and res.frozen == {"k_n": K_N}  # frozen: exactly as given
    assert res.identifiable == {"gamma_n": True}
    assert res.simulations >= res.iterations + 1
    # one measured value for one parameter and no sigma: no uncertainty can be estimated
    assert res.uncertainty == {"gamma_n": None} and res.uncertainty_basis is None


def test_stiffness_and_damping_from_restitution_and_contact_time():
    k_true = 5e5
    g_true = gamma_closed(0.7, k_true)
    t = Restitution(v_normal=[1.0], e_n=[0.7], t_c=[t_c_closed(k_true, g_true)])
    model = CollisionModel(t, ImpactSetup(), dict(k_n=K_N, gamma_n=GAMMA_N))
    res = F.fit(model, ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N), ("k_n", "gamma_n")))
    assert res.converged and res.iterations <= 30, res.reason
    assert abs(res.fitted["k_n"] / k_true - 1) <= 1e-4 and abs(res.fitted["gamma_n"] / g_true - 1) <= 1e-4
    assert all(res.identifiable.values())


def test_stiffness_from_restitution_alone_is_not_identifiable():
    """Hooke e_n depends on gamma_n^2 m_eff / k_n only: e_n at two speeds cannot fix k_n
    and gamma_n apart. The result says so and returns no number for either."""
    t = Restitution(v_normal=[1.0, 2.0], e_n=[0.7, 0.7])
    model = CollisionModel(t, ImpactSetup(), dict(k_n=K_N, gamma_n=GAMMA_N))
    res = F.fit(model, ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N), ("k_n", "gamma_n")))
    assert res.identifiable == {"k_n": False, "gamma_n": False}
    assert res.fitted == {"k_n": None, "gamma_n": None}
    assert res.singular_values[1] < 1e-6 * res.singular_values[0]
    # ... while the combination it does determine is right: e_n of the endpoint
    assert abs(res.predicted["e_n"][0] / 0.7 - 1) < 1e-6


@pytest.mark.parametrize("law", ["hertz", "hertz_lammps"])
def test_hertz_curve_recovers_held_out_stiffness_and_damping(law):
    """e_n at five speeds and t_c at one, generated by the engine at other settings:
    (k_n, gamma_n) within 1e-3 (measured 3e-5 and 1.5e-4)."""
    truth = dict(k_n=3e5, gamma_n=400.0)
    speeds = [0.2, 0.5, 1.0, 2.0, 4.0]
    setup = ImpactSetup(model=law)
    data = held_out(Restitution(v_normal=speeds, e_n=[0.5] * 5), setup, truth)
    assert np.all((data["e_n"] > 0.6) & (data["e_n"] < 0.95)) and np.all(np.diff(data["e_n"]) < 0)
    t = Restitution(v_normal=speeds, e_n=data["e_n"], t_c=[np.nan, np.nan, data["t_c"][2], np.nan, np.nan])
    model = CollisionModel(t, setup, dict(k_n=1e5, gamma_n=100.0))
    res = F.fit(model, ParameterSpace(dict(k_n=1e5, gamma_n=100.0), ("k_n", "gamma_n")))
    assert res.converged, res.reason
    assert abs(res.fitted["k_n"] / truth["k_n"] - 1) <= 1e-3, res.fitted
    assert abs(res.fitted["gamma_n"] / truth["gamma_n"] - 1) <= 1e-3, res.fitted
    # with more measured values than parameters the residuals give an uncertainty
    assert res.uncertainty_basis == "residuals" and all(u > 0 for u in res.uncertainty.values())


IMPACT_ANGLES = [5.0, 15.0, 30.0, 45.0, 60.0, 75.0, 85.0]


def _impact_table(mu, angles=IMPACT_ANGLES, **columns):
    setup = ImpactSetup(wall=True, friction=True)
    truth = dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=2.0 / 7.0, mu=mu)
    data = held_out(ObliqueImpacts(incidence_deg=angles, rebound_angle_deg=[0.0] * len(angles)), setup, truth)
    return setup, data


@pytest.mark.parametrize("mu", [0.1, 0.3, 0.9])
def test_oblique_impacts_recover_held_out_friction(mu):
    """Rebound angles at 5-85 degrees (sticking to gross sliding): mu within 1e-2
    (measured 5e-4, 8e-4, 4e-4), from a start of 0.5."""
    setup, data = _impact_table(mu)
    # the table spans both regimes: tangential restitution near 1 (sticking) at 5
    # degrees and gross sliding (rebound angle well above the incidence's) at 85
    t = ObliqueImpacts(incidence_deg=IMPACT_ANGLES, rebound_angle_deg=data["rebound_angle_deg"])
    start = dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=2.0 / 7.0, mu=0.5)
    res = F.fit(CollisionModel(t, setup, start), ParameterSpace(start, ("mu",)))
    assert res.converged and res.identifiable["mu"], res.reason
    assert abs(res.fitted["mu"] / mu - 1) <= 1e-2, res.fitted
    assert res.frozen == {"k_n": K_N, "gamma_n": GAMMA_N, "k_t_ratio": 2.0 / 7.0}
    assert all(res.endpoint[k] == v for k, v in res.frozen.items())


def test_fit_starting_at_zero_friction_crosses_into_sliding():
    """A start at mu = 0 (frictionless sliding; friction is the setup's switch, not
    mu's): the gradient fit alone (no pre-search) moves mu to the held-out 0.3."""
    setup, data = _impact_table(0.3)
    t = ObliqueImpacts(incidence_deg=IMPACT_ANGLES, rebound_angle_deg=data["rebound_angle_deg"])
    start = dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=2.0 / 7.0, mu=0.0)
    model = CollisionModel(t, setup, start)
    assert model.rows.scene.friction and model.rows.params.tangential is not None
    res = F.fit(model, ParameterSpace(start, ("mu",)), presearch=False)
    assert res.start["mu"] == 1e-4  # the log map's floor for a start of 0
    assert res.converged and abs(res.fitted["mu"] / 0.3 - 1) <= 1e-2, (res.reason, res.fitted)


def test_friction_from_impacts_that_all_stick_is_not_identifiable():
    """mu = 0.9 and incidences up to 15 degrees: tan(15) (2/7) = 0.08 << mu, no row
    reaches the Coulomb cap except in the last steps of a damped contact; the result
    says mu is not identifiable and returns no value. (Seven rows, as the other impact
    tables: the compiled fit is reused.)"""
    angles = [1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0]
    setup, data = _impact_table(0.9, angles)
    t = ObliqueImpacts(incidence_deg=angles, rebound_angle_deg=data["rebound_angle_deg"])
    start = dict(k_n=K_N, gamma_n=GAMMA_N, k_t_ratio=2.0 / 7.0, mu=0.5)
    res = F.fit(CollisionModel(t, setup, start), ParameterSpace(start, ("mu",)), max_iterations=10)
    assert res.identifiable == {"mu": False} and res.fitted == {"mu": None}, res.log_std


def test_converged_is_withheld_when_the_iterations_stop_early():
    model = CollisionModel(Restitution(v_normal=[1.0], e_n=[0.5]), ImpactSetup(), dict(k_n=K_N, gamma_n=GAMMA_N))
    res = F.fit(model, ParameterSpace(dict(k_n=K_N, gamma_n=GAMMA_N), ("gamma_n",)), max_iterations=1)
    assert not res.converged and "max_iterations" in res.reason
    assert abs(res.endpoint["gamma_n"] / gamma_closed(0.5) - 1) > 1e-3  # it was indeed not there


# ---------------------------------------------------------------- command line
def _last_json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_cli_restitution_json(capsys, tmp_path):
    out = tmp_path / "fit.json"
    rc = main(["calibrate", "restitution", "--target-e", "0.5", "--k-n", "2e5", "--json", "--out", str(out)])
    assert rc == 0
    res = _last_json(capsys)
    for key in ("k_n", "gamma_n", "e_n", "t_c", "iterations", "simulations", "loss_history", "converged"):
        assert key in res, key
    assert res["converged"] and res["k_n"] == 2e5
    assert abs(res["gamma_n"] / gamma_closed(0.5) - 1) <= 1e-4 and abs(res["e_n"] / 0.5 - 1) <= 1e-6
    assert json.loads(out.read_text())["fit"] == ["gamma_n"]
    # an existing result file is not overwritten
    assert main(["calibrate", "restitution", "--target-e", "0.5", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_cli_impacts_json_and_plot(capsys, tmp_path):
    setup, data = _impact_table(0.3)
    rows = "\n".join(f"{a},{b}" for a, b in zip(IMPACT_ANGLES, data["rebound_angle_deg"]))
    path = _write(tmp_path, "impacts.csv", "incidence_deg,rebound_angle_deg\n" + rows + "\n")
    rc = main(["calibrate", "impacts", "--data", path, "--fit", "mu", "--k-n", "2e5", "--gamma-n", "50",
               "--wall", "--json", "--plot", "--out", str(tmp_path / "impacts_fit.json")])
    assert rc == 0
    res = _last_json(capsys)
    for key in ("mu", "iterations", "simulations", "loss_history", "predicted", "uncertainty", "identifiable"):
        assert key in res, key
    assert abs(res["mu"] / 0.3 - 1) <= 1e-2 and res["identifiable"] == {"mu": True}
    assert len(res["predicted"]) == len(IMPACT_ANGLES)
    assert all(os.path.isfile(p) for p in res["figures"]) and len(res["figures"]) >= 2
    # jaxdem plot draws the same figures from the saved result
    assert main(["plot", str(tmp_path / "impacts_fit.json"), "--out-dir", str(tmp_path / "again"), "--json"]) == 0
    assert len(_last_json(capsys)["figures"]) == len(res["figures"])


@pytest.mark.parametrize("argv,message", [
    (["calibrate", "restitution", "--target-e", "1.5"], "--target-e"),
    (["calibrate", "restitution", "--target-e", "0.5", "--k-n", "-2"], "--k-n"),
    (["calibrate", "restitution", "--target-e", "0.5", "0.6", "--v-normal", "1"], "--v-normal"),
    (["calibrate", "impacts", "--data", "/nonexistent/t.csv", "--fit", "mu"], "no such file"),
    (["calibrate", "impacts", "--data", "x.csv", "--fit", "colour"], "--fit"),
])
def test_cli_refuses_bad_input_in_one_line(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
