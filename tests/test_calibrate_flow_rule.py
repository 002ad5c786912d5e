"""Friction from steady chute flows (calibrate/: targets, the secant fit, the chute
ensembles and `jaxdem calibrate flow-rule` with its run file and --resume).

The secant fit's arithmetic is checked against its closed form on a linear model
V_t(mu) = a_t + b_t mu (the Gauss-Newton step of a linear least-squares problem lands on
its solution), its verdicts on evaluations that lack each piece of evidence, and the
chute job end to end on a pile of ~100 grains: an interrupted fit resumed from its run
file gives the uninterrupted fit's numbers bit for bit.
"""
import dataclasses
import json
import math
import os
import warnings

import numpy as np
import pytest

from calibrate import chutes as CM
from calibrate.chutes import Evaluation
from calibrate.secant import MAX_VARIANCE_INFLATION, fit, secant_step
from calibrate.targets import FlowRuleTargets, TargetError
from jaxdem.analysis.statistics import t95
from jaxdem.app.cli import main


def _write(tmp_path, text, name="targets.csv"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


# ---------------------------------------------------------------- targets
FLOW_BAD = [
    ("theta_deg,h,mean_vx\n24,10,1.0\n90,10,1.0\n", "line 3, row 2, column 'theta_deg': 90.0 is outside"),
    ("theta_deg,h,mean_vx\n24,10,0\n", "column 'mean_vx': 0.0 is outside the valid range 0 < mean_vx"),
    ("theta_deg,h,mean_vx\n24,5,1.0\n", "line 2, flow row 1, column 'h': 5 d is too thin"),
    ("theta_deg,h,mean_vx\n24,10,\n", "line 2, row 1, column 'mean_vx': empty; a flow row needs h and mean_vx"),
    ("theta_deg,h,mean_vx,h_stop\n24,10,1.0,4\n", "an h_stop row takes theta_deg and h_stop only; column 'h'"),
    ("theta_deg,h_stop\n24,4\n", "no flow rows"),
    ("theta_deg,h,mean_vx,depth\n24,10,1.0,3\n", "unknown column 'depth'"),
    ("theta_deg,h,mean_vx,sigma\n24,10,1.0,-0.1\n", "column 'sigma': -0.1 is outside"),
]


@pytest.mark.parametrize("text, message", FLOW_BAD)
def test_bad_flow_rule_csv_is_refused_naming_row_and_column(tmp_path, text, message):
    with pytest.raises(TargetError, match=None) as err:
        FlowRuleTargets.from_csv(_write(tmp_path, text))
    assert message in str(err.value), str(err.value)


def test_flow_rule_csv_reads_flow_and_h_stop_rows_apart(tmp_path):
    t = FlowRuleTargets.from_csv(_write(tmp_path, "theta_deg,h,mean_vx,sigma,h_stop\n24,10,1.2,,\n\n"
                                                  "22,,,,5.5\n26,12,2.5,0.1,\n"))
    assert t.theta_deg.tolist() == [24.0, 26.0] and t.h.tolist() == [10.0, 12.0]
    assert np.isnan(t.sigma[0]) and t.sigma[1] == 0.1
    assert t.stop_theta_deg.tolist() == [22.0] and t.stop_h.tolist() == [5.5]
    assert t.lines == (2, 5)
    dup = FlowRuleTargets.from_csv(_write(tmp_path, "theta_deg,h,mean_vx\n24,10,1\n24,10,1.1\n", "dup.csv"))
    with pytest.raises(TargetError, match="line 3, flow row 2: theta_deg = 24, h = 10 repeats line 2"):
        dup.check_unique()


# ---------------------------------------------------------------- the secant fit
def _ev(mu, v, sem, steady=True):
    n = len(v)
    return Evaluation({"mu": mu}, np.asarray(v, float), np.full(n, sem), np.full(n, steady),
                      tuple("" if steady else "seed 0: transient (short)" for _ in range(n)), 1, n, 1.0, 0.0)


A, B = np.array([2.0, 3.0, 1.5]), np.array([-2.0, -3.5, -1.0])  # V_t = A_t + B_t mu


def test_first_step_is_a_probe_towards_more_friction_where_the_flow_is_too_fast():
    target = A + B * 0.4
    p = secant_step([_ev(0.3, A + B * 0.3, 0.01)], target, probe=0.1)  # too fast at 0.3
    assert p.next_point["mu"] == pytest.approx(0.4) and p.step is None and not p.converged and not p.identifiable["mu"]
    p = secant_step([_ev(0.5, A + B * 0.5, 0.01)], target, probe=0.1)  # too slow at 0.5
    assert p.next_point["mu"] == pytest.approx(0.4)


def test_secant_step_on_a_linear_model_lands_on_the_least_squares_solution():
    sigma = np.array([0.05, 0.1, np.nan])
    target = A + B * 0.42 + np.array([0.03, -0.02, 0.01])  # not exactly on the line: a least-squares problem
    evs = [_ev(0.3, A + B * 0.3, 0.02), _ev(0.5, A + B * 0.5, 0.02)]
    p = secant_step(evs, target, sigma, max_step=1.0)
    w = 1.0 / (np.nan_to_num(sigma) ** 2 + 0.02 ** 2)
    best = np.sum(w * B * (target - A)) / np.sum(w * B * B)  # argmin sum w (A + B mu - target)^2
    assert p.next_point["mu"] == pytest.approx(best, rel=1e-12)
    assert p.sigma["mu"] == pytest.approx(1.0 / math.sqrt(np.sum(w * B * B)), rel=1e-12)
    assert p.slope["mu"] == pytest.approx(np.mean(B), rel=1e-12)  # equal errors: the plain mean of the slopes
    assert p.loss == pytest.approx(np.mean(w * (A + B * 0.5 - target) ** 2), rel=1e-12)
    assert p.identifiable["mu"] and not p.converged  # 0.5 is many sigma_mu from the solution
    at = secant_step(evs + [_ev(best, A + B * best, 0.02)], target, sigma)
    assert at.converged and abs(at.step["mu"]) < 1e-9, at.reason


def test_converged_is_withheld_without_steady_flow_or_a_resolved_slope():
    target = A + B * 0.4
    evs = [_ev(0.3, A + B * 0.3, 0.02), _ev(0.4, A + B * 0.4, 0.02, steady=False)]
    p = secant_step(evs, target)
    assert p.identifiable["mu"] and abs(p.step["mu"]) < 1e-9 and not p.converged and "not steady" in p.reason
    flat = [_ev(0.3, A, 0.5), _ev(0.4, A + 0.01, 0.5)]  # slope 0.1 +- 7: not resolved
    p = secant_step(flat, A)
    assert not p.identifiable["mu"] and not p.converged and "not resolved" in p.reason


def test_steps_are_capped_and_kept_in_bounds():
    target = A + B * 1.9
    p = secant_step([_ev(0.3, A + B * 0.3, 0.01), _ev(0.4, A + B * 0.4, 0.01)], target, max_step=0.2)
    assert p.next_point["mu"] == pytest.approx(0.6) and "capped at 0.2" in p.reason
    p = secant_step([_ev(1.9, A + B * 1.9, 0.01), _ev(2.0, A + B * 2.0, 0.01)], A + B * 2.5, bounds=(0.02, 2.0))
    assert p.next_point["mu"] == 2.0 and "held at its bound" in p.reason and not p.converged


class _Noisy:
    """V_t(mu) = A_t + B_t mu + noise of standard deviation `sem` (seeded)."""

    def __init__(self, sem, slope=B):
        self.sem, self.slope, self.rng = sem, slope, np.random.default_rng(5)

    def evaluate(self, point):
        mu = point["mu"]
        return _ev(mu, A + self.slope * mu + self.rng.normal(0.0, self.sem, 3), self.sem)


def test_fit_recovers_mu_within_its_error_and_says_converged():
    truth = 0.62
    evs, p = fit(_Noisy(0.01), {"mu": 0.5}, A + B * truth, max_iterations=10)
    assert p.converged, p.reason
    assert abs(evs[-1].point["mu"] - truth) < 3 * p.sigma["mu"] + 1e-3, (evs[-1].mu, p.sigma["mu"])
    assert len(evs) <= 6


def test_fit_of_data_that_do_not_depend_on_mu_is_never_converged():
    evs, p = fit(_Noisy(0.05, slope=np.zeros(3)), {"mu": 0.5}, A + 0.2, max_iterations=5)
    assert len(evs) == 5 and not p.converged and not p.identifiable["mu"]


def _coverage(common, per_seed=True, k=8, trials=600, s_p=0.05, s_w=0.01, truth=0.55, width=1.0):
    """Fraction of secant fits whose next point is within `width` sigma of the truth, on piles
    (k seeds, four rows) whose offsets N(0, s_p) are one per seed at every row (`common`)
    or one per seed and row, persisting over the evaluations (the same piles, warm-started),
    plus window noise s_w; sems as `ChuteModel.evaluate` forms them."""
    a, b = np.array([2.0, 3.0, 1.5, 2.5]), np.array([-2.0, -3.5, -1.0, -2.5])
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(trials):
        offset = rng.normal(0.0, s_p, (k, 1 if common else 4)) * np.ones((1, 4))
        evs = []
        for mu in (0.45, 0.5, 0.6):
            v = a + b * mu + offset + rng.normal(0.0, s_w, (k, 4))
            sem = np.sqrt(np.maximum(np.var(v, axis=0, ddof=1), s_w ** 2) / k)
            evs.append(Evaluation({"mu": mu}, v.mean(axis=0), sem, np.ones(4, bool), ("",) * 4, 1, 4, 1.0, 0.0,
                                  per_seed=v if per_seed else None))
        p = secant_step(evs, a + b * truth, np.full(4, 1e-3), max_step=1.0)
        hits += abs(p.next_point["mu"] - truth) <= width * p.sigma["mu"]
    return hits / trials


def test_sigma_covers_the_truth_when_a_seed_is_fast_at_every_row():
    """A pile's offset shared by its rows does not average down over rows: sigma from
    the seeds' deviations covers the truth about as often as one sigma of a t with k - 1
    = 7 degrees of freedom does (0.65; binomial sd 0.02 over 600 fits), where the rows
    taken as independent cover it 0.40 of the time; with offsets independent per row it
    stays at the independent rows' coverage (no inflation)."""
    assert 0.58 <= _coverage(common=True) <= 0.72
    assert _coverage(common=True, per_seed=False) < 0.48
    independent = _coverage(common=False)
    assert 0.56 <= independent <= 0.72
    assert abs(independent - _coverage(common=False, per_seed=False)) < 0.06


@pytest.mark.parametrize("seeds, basis", [([0, 1], "2 seeds' piles: 1 degree of freedom"),
                                          ([0, 1, 2], "3 seeds' piles: 2 degrees of freedom"),
                                          ([4], "one seed's piles: their window noise only")])
def test_printed_error_says_how_many_seeds_it_rests_on(capsys, seeds, basis):
    import argparse
    from calibrate.flow_rule_cli import _report
    band = [0.61 - 0.05 * t95(len(seeds) - 1), 0.61 + 0.05 * t95(len(seeds) - 1)] if len(seeds) > 1 else None
    summary = dict(mu=0.61, fit=["mu"], seeds=seeds, uncertainty={"mu": 0.05}, interval_95={"mu": band},
                   converged=True, reason="why", iterations=3, simulations=6, particle_steps=1e6, wall_time=1.0,
                   predicted=[])
    _report(argparse.Namespace(plot=False, json=False), summary, "fit.h5")
    line = capsys.readouterr().out.splitlines()[0]
    assert line.startswith(f"mu = 0.61 +- 0.05 (one standard error; {basis}")
    assert ("95% interval" in line) == (band is not None)
    if band is not None:
        assert line.endswith(f"; 95% interval {band[0]:.3g} to {band[1]:.3g} (Student's t)")


def test_interval_95_is_students_t_on_the_seeds_degrees_of_freedom():
    """`calibrate flow-rule`'s interval_95: the last point -+ t95(seeds - 1) sigma (12.71 for
    2 seeds, 4.303 for 3); none for one seed (the spread between piles not measured) or
    where the coefficient is not identifiable. On the offset model above (one offset per
    seed at every row) the t interval covers the truth at least at its 95% (binomial sd
    0.009; measured 0.98 with 2 seeds, 0.95 with 8), where 1.96 sigma covers 0.66 of the
    time with 2 seeds."""
    from types import SimpleNamespace

    from calibrate.flow_rule_cli import summarize
    targets = FlowRuleTargets([23.0, 24.0, 25.0], [10.0, 10.0, 10.0], A + B * 0.42, np.full(3, 0.01))
    settings = dict(fit=["mu"], start={"mu": 0.3}, probe={"mu": 0.1}, max_step={"mu": 0.2},
                    bounds={"mu": [0.02, 2.0]}, memory=3)
    evs = [_ev(0.3, A + B * 0.3, 0.02), _ev(0.5, A + B * 0.5, 0.02)]
    flat = [_ev(0.3, A, 0.5), _ev(0.4, A + 0.01, 0.5)]
    for seeds, t in (((0, 1), 12.71), ((0, 1, 2), 4.303), ((4,), None)):
        model = SimpleNamespace(setup=SimpleNamespace(seeds=seeds), total_settle_particle_steps=0)
        p = secant_step(evs, targets.mean_vx, targets.sigma, names=("mu",), probe=0.1, max_step=0.2, memory=3)
        s = summarize(targets, model, evs, p, settings)
        u = s["uncertainty"]["mu"]
        assert u == p.sigma["mu"] > 0 and s["uncertainty_dof"] == (None if t is None else len(seeds) - 1)
        assert s["interval_95"]["mu"] == (None if t is None else pytest.approx([0.5 - t * u, 0.5 + t * u]))
        p = secant_step(flat, A, names=("mu",), memory=3)
        assert summarize(targets, model, flat, p, settings)["interval_95"] == {"mu": None}
    assert _coverage(common=True, k=2, width=12.71) >= 0.93
    assert 0.92 <= _coverage(common=True, k=8, width=2.365) <= 0.98
    assert _coverage(common=True, k=2, width=1.96) < 0.75


# two coefficients: V_t = A_t + B_t mu + C_t mu_roll (C not parallel to B)
C = np.array([-0.5, -3.0, -2.0])
TWO = ("mu", "mu_roll")


def _ev2(mu, mu_roll, sem, slope_roll=C, steady=True):
    ev = _ev(mu, A + B * mu + slope_roll * mu_roll, sem, steady)
    return Evaluation({"mu": mu, "mu_roll": mu_roll}, *dataclasses.astuple(ev)[1:])


def test_two_coefficients_are_probed_one_after_the_other():
    target = A + B * 0.4 + C * 0.2
    p = secant_step([_ev2(0.3, 0.1, 0.01)], target, names=TWO, probe=0.1)  # too fast: more resistance
    assert p.next_point == pytest.approx({"mu": 0.4, "mu_roll": 0.1}) and not p.converged
    p = secant_step([_ev2(0.3, 0.1, 0.01), _ev2(0.4, 0.1, 0.01)], target, names=TWO, probe=0.1)
    assert p.next_point == pytest.approx({"mu": 0.4, "mu_roll": 0.2}) and p.step is None
    assert "dV/dmu_roll not measured yet" in p.reason


def test_two_coefficient_step_lands_on_the_least_squares_solution():
    sigma = np.array([0.05, 0.1, 0.08])
    target = A + B * 0.45 + C * 0.25 + np.array([0.02, -0.03, 0.01])
    evs = [_ev2(0.3, 0.1, 0.02), _ev2(0.4, 0.1, 0.02), _ev2(0.4, 0.2, 0.02)]
    p = secant_step(evs, target, sigma, names=TWO, max_step=1.0)
    w = 1.0 / (sigma ** 2 + 0.02 ** 2)
    J = np.stack([B, C], axis=1)
    info = J.T @ (w[:, None] * J)
    best = np.linalg.solve(info, J.T @ (w * (target - A)))  # argmin sum w (A + J p - target)^2
    cov = np.linalg.inv(info)
    assert [p.next_point[n] for n in TWO] == pytest.approx(best.tolist(), rel=1e-10)
    assert [p.sigma[n] for n in TWO] == pytest.approx(np.sqrt(np.diag(cov)).tolist(), rel=1e-10)
    assert p.slope == pytest.approx({"mu": np.mean(B), "mu_roll": np.mean(C)}, rel=1e-10)
    assert all(p.identifiable.values()) and not p.converged
    at = secant_step(evs + [_ev2(*best, 0.02)], target, sigma, names=TWO)
    assert at.converged and max(abs(x) for x in at.step.values()) < 1e-9, at.reason


def test_coefficients_that_act_alike_are_not_identifiable():
    """C nearly parallel to B: the flows cannot tell mu from mu_roll. Each slope is
    resolved, but the variances are inflated far beyond MAX_VARIANCE_INFLATION, so
    neither is identifiable and the fit is not converged even on the data's own line."""
    alike = 0.5 * B + np.array([0.01, -0.01, 0.0])
    target = A + B * 0.4 + alike * 0.2
    evs = [_ev2(0.3, 0.1, 0.01, alike), _ev2(0.4, 0.1, 0.01, alike), _ev2(0.4, 0.2, 0.01, alike),
           _ev2(0.4, 0.2, 0.01, alike)]
    p = secant_step(evs, target, names=TWO)
    assert not any(p.identifiable.values()) and not p.converged
    assert "not told apart" in p.reason and all(abs(p.slope[n]) > 2 * p.slope_error[n] for n in TWO)
    inflation = 1.0 / (1.0 - np.dot(B, alike) ** 2 / (np.dot(B, B) * np.dot(alike, alike)))  # 1 / (1 - rho^2)
    assert inflation > 100 * MAX_VARIANCE_INFLATION


def test_a_combination_the_targets_do_not_see_is_not_stepped_along():
    """C = 0.5 B: V depends on mu + 0.5 mu_roll alone. The step moves along (1, 0.5) only,
    onto the least-squares value of that combination, and nothing is identifiable."""
    target = A + B * 0.45
    evs = [_ev2(0.3, 0.1, 0.01, 0.5 * B), _ev2(0.4, 0.1, 0.01, 0.5 * B), _ev2(0.4, 0.2, 0.01, 0.5 * B)]
    p = secant_step(evs, target, names=TWO, max_step=1.0)
    d = np.array([p.step["mu"], p.step["mu_roll"]])
    assert abs(d[0] * 0.5 - d[1]) < 1e-9 * abs(d).max() and abs(d).max() > 0.01  # along (1, 0.5)
    assert p.next_point["mu"] + 0.5 * p.next_point["mu_roll"] == pytest.approx(0.45, rel=1e-9)
    assert not any(p.identifiable.values()) and not p.converged and "not told apart" in p.reason


class _Noisy2:
    """V_t = A4_t + B4_t mu + C4_t mu_roll + noise (seeded), four targets."""
    a, b, c = np.array([2.0, 3.0, 1.5, 2.5]), np.array([-2.0, -3.5, -1.0, -2.5]), np.array([-0.3, -3.0, -2.0, 0.5])

    def __init__(self, sem):
        self.sem, self.rng = sem, np.random.default_rng(7)

    def evaluate(self, point):
        v = self.a + self.b * point["mu"] + self.c * point["mu_roll"] + self.rng.normal(0.0, self.sem, 4)
        return Evaluation(dict(point), v, np.full(4, self.sem), np.ones(4, bool), ("",) * 4, 1, 4, 1.0, 0.0)


def test_two_coefficient_fit_recovers_both_within_their_errors():
    truth = {"mu": 0.55, "mu_roll": 0.15}
    m = _Noisy2(0.01)
    evs, p = fit(m, {"mu": 0.4, "mu_roll": 0.3}, m.a + m.b * truth["mu"] + m.c * truth["mu_roll"],
                 max_iterations=12)
    assert p.converged, p.reason
    for n in TWO:
        assert abs(evs[-1].point[n] - truth[n]) < 3 * p.sigma[n] + 1e-3, (n, evs[-1].point, p.sigma)


def test_stop_angle_interpolates_the_crossing_and_names_a_ramp_without_one():
    from calibrate.stops import STOP_VELOCITY, stop_angle
    thetas = np.array([24.0, 23.5, 23.0, 22.5])
    angle, why = stop_angle(thetas, [0.8, 0.4, 0.2 * STOP_VELOCITY + 0.0, 0.0])
    f = (0.4 - STOP_VELOCITY) / (0.4 - 0.2 * STOP_VELOCITY)  # linear in angle between 23.5 and 23
    assert why == "" and angle == pytest.approx(23.5 - 0.5 * f, rel=1e-12)
    angle, why = stop_angle(thetas, [0.8, 0.6, 0.4, 0.3])
    assert angle == 22.5 and "still moving at theta = 22.5 deg" in why  # censored at the ramp's end
    angle, why = stop_angle(thetas, [0.01, 0.0, 0.0, 0.0])
    assert angle == 24.0 and "stopped before the ramp" in why and "--stop-margin" in why


def test_probe_direction_reads_a_stop_angle_the_other_way():
    """An h_stop row whose layers stop too steeply asks for less friction (its value rises
    with resistance), where a flow row that is too fast asks for more."""
    flows = _ev(0.5, A + B * 0.5, 0.01)
    both = dataclasses.replace(flows, mean_vx=np.append(flows.mean_vx, 24.0), sem=np.append(flows.sem, 0.1),
                               steady=np.append(flows.steady, True), reasons=flows.reasons + ("",))
    target = np.append(A + B * 0.5, 22.0)  # flows on target, the layers stop 2 degrees too steep
    p = secant_step([both], target, signs=np.array([1.0, 1.0, 1.0, -1.0]))
    assert p.next_point["mu"] == pytest.approx(0.4)
    p = secant_step([both], target)  # read as a flow row: the other way
    assert p.next_point["mu"] == pytest.approx(0.6)


# exact rows beside the flows: mu and gamma_n, the flows V_t = A_t + B_t mu + G_t gamma_n,
# the impact rows e_i = a_i + b_i gamma_n (residuals in sigma units, exact slopes)
MG = ("mu", "gamma_n")
G_FLOW = np.array([-0.004, 0.002, -0.006])  # not parallel to B
E_A, E_B = np.array([-3.0, -2.5]), np.array([0.05, 0.04])
STEP = dict(names=MG, probe={"mu": 0.1, "gamma_n": 5.0}, max_step={"mu": 1.0, "gamma_n": 100.0},
            bounds={"mu": (0.02, 2.0), "gamma_n": (0.0, 800.0)})


def _exact_rows(gamma_n, slope=E_B):
    return dict(residuals=(E_A + slope * gamma_n).tolist(), jacobian=np.stack([np.zeros(2), slope], 1).tolist(),
                separated=True, predicted={})


def _evg(mu, gamma_n, sem, flow_slope=G_FLOW, rows=_exact_rows, noise=None):
    v = A + B * mu + flow_slope * gamma_n + (0.0 if noise is None else noise)
    ev = _ev(mu, v, sem)
    return dataclasses.replace(ev, point={"mu": mu, "gamma_n": gamma_n}, exact=rows(gamma_n))


def test_exact_rows_join_the_least_squares():
    """Flows and impact rows in one Gauss-Newton step: from points that span both
    coefficients the step lands on the combined least-squares solution, with the
    covariance of the combined information and the loss over all n + m residuals."""
    sigma = np.array([0.05, 0.1, 0.08])
    target = A + B * 0.45 + G_FLOW * 62.0 + np.array([0.02, -0.03, 0.01])
    evs = [_evg(0.3, 50.0, 0.001), _evg(0.4, 50.0, 0.001), _evg(0.4, 60.0, 0.001)]
    p = secant_step(evs, target, sigma, **STEP)
    w = 1.0 / (sigma ** 2 + 0.001 ** 2)
    J = np.stack([B, G_FLOW], axis=1)
    E = np.stack([np.zeros(2), E_B], axis=1)
    info = J.T @ (w[:, None] * J) + E.T @ E
    best = np.linalg.solve(info, J.T @ (w * (target - A)) - E.T @ E_A)  # argmin sum w r^2 + sum e^2
    assert [p.next_point[n] for n in MG] == pytest.approx(best.tolist(), rel=1e-9)
    assert [p.sigma[n] for n in MG] == pytest.approx(np.sqrt(np.diag(np.linalg.inv(info))).tolist(), rel=1e-9)
    r, e = A + B * 0.4 + G_FLOW * 60.0 - target, E_A + E_B * 60.0
    assert p.loss == pytest.approx((np.sum(w * r * r) + np.sum(e * e)) / 5, rel=1e-12)
    assert p.slope["mu"] == pytest.approx(np.mean(B), rel=1e-9)  # equal errors: the plain mean
    assert all(p.identifiable.values())
    at = secant_step(evs + [_evg(*best, 0.001)], target, sigma, **STEP)
    assert at.converged and max(abs(x) for x in at.step.values()) < 1e-6, at.reason


def test_impact_rows_alone_set_gamma_n_where_the_flows_do_not_resolve_it():
    """Flows that do not see gamma_n (noise only): its flow slopes are not resolved and
    not used, its step is the impact rows' own and mu's the flows' own (the rows' exact
    zero slope in mu is not pooled with the flows' dV/dmu); gamma_n held fixed over the
    points is not probed (the rows fix it) and has no flow slope at all."""
    rng = np.random.default_rng(3)
    target = A + B * 0.45
    evs = [_evg(mu, g, 0.01, flow_slope=np.zeros(3), noise=rng.normal(0, 0.01, 3))
           for mu, g in ((0.3, 50.0), (0.4, 50.0), (0.4, 58.0))]
    p = secant_step(evs, target, **STEP)
    assert p.identifiable == {"mu": True, "gamma_n": True}
    assert p.next_point["gamma_n"] == pytest.approx(-np.sum(E_A * E_B) / np.sum(E_B ** 2), rel=1e-9)
    assert abs(p.slope["gamma_n"]) < 2 * p.slope_error["gamma_n"]  # measured, not resolved
    assert p.sigma["gamma_n"] == pytest.approx(1.0 / np.sqrt(np.sum(E_B ** 2)), rel=1e-9)
    held = [_evg(mu, 60.0, 0.01) for mu in (0.3, 0.4, 0.45)]
    p = secant_step(held, target, **STEP)
    assert p.step is not None and p.slope["gamma_n"] is None and p.slope["mu"] == pytest.approx(np.mean(B))
    assert p.next_point["gamma_n"] == pytest.approx(-np.sum(E_A * E_B) / np.sum(E_B ** 2), rel=1e-9)


def test_probe_of_mu_while_the_impact_rows_step_gamma_n():
    p = secant_step([_evg(0.3, 50.0, 0.01)], A + B * 0.4, **STEP)  # too fast: more friction
    g_star = -np.sum(E_A * E_B) / np.sum(E_B ** 2)
    assert p.next_point == pytest.approx({"mu": 0.4, "gamma_n": g_star}) and p.step is None
    assert "gamma_n stepped by the impact rows alone" in p.reason and not p.converged


def test_gamma_n_not_fixed_by_weak_impact_rows_is_not_identifiable():
    """Impact rows with a slope so weak that ln gamma_n is known to worse than a factor e
    (and flows that do not see it): gamma_n is not identifiable, nothing is converged;
    collisions that did not end withhold converged too."""
    weak = lambda g: _exact_rows(g, slope=np.array([1e-3, 1e-3]))
    evs = [_evg(mu, g, 0.01, flow_slope=np.zeros(3), rows=weak) for mu, g in ((0.3, 50.0), (0.4, 50.0), (0.4, 58.0))]
    p = secant_step(evs, A + B * 0.45, **STEP)
    assert p.identifiable == {"mu": True, "gamma_n": False} and not p.converged
    assert "gamma_n not fixed by the impact rows" in p.reason
    ended = lambda g: dict(_exact_rows(g), separated=False)
    g_star = -np.sum(E_A * E_B) / np.sum(E_B ** 2)
    evs = [_evg(mu, g, 0.01, rows=ended) for mu, g in ((0.3, 50.0), (0.4, 50.0), (0.45, g_star), (0.45, g_star))]
    p = secant_step(evs, A + B * 0.45 + G_FLOW * g_star, **STEP)
    assert all(p.identifiable.values()) and not p.converged and "did not all end" in p.reason


class _NoisyG(_Noisy):
    """`_Noisy`'s flows plus G_FLOW gamma_n."""

    def evaluate(self, point):
        ev = super().evaluate(point)
        return dataclasses.replace(ev, point=dict(point), mean_vx=ev.mean_vx + G_FLOW * point["gamma_n"])


def test_fit_with_impact_rows_recovers_mu_and_gamma_n():
    truth = {"mu": 0.55, "gamma_n": -np.sum(E_A * E_B) / np.sum(E_B ** 2)}
    evs, p = fit(_NoisyG(0.01), {"mu": 0.4, "gamma_n": 40.0}, A + B * truth["mu"] + G_FLOW * truth["gamma_n"],
                 max_iterations=12, exact=lambda point: _exact_rows(point["gamma_n"]),
                 **{k: v for k, v in STEP.items() if k != "names"})
    assert p.converged, p.reason
    for n in MG:
        assert abs(evs[-1].point[n] - truth[n]) < 3 * p.sigma[n] + 1e-3, (n, evs[-1].point, p.sigma)
    assert all(e.exact is not None for e in evs)


# ---------------------------------------------------------------- the job, end to end
TINY = ["--lx", "4", "--ly", "4", "--base", "rough", "--seeds", "0,1", "--settle-steps", "2000",
        "--develop-steps", "2000", "--relax-steps", "1000", "--average-steps", "2000", "--sample-every", "200"]


def _fit(capsys, argv):
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def _interrupted(capsys, monkeypatch, argv):
    """`_fit` of argv with a KeyboardInterrupt in the fit's second chute evaluation."""
    real = CM.ChuteModel.evaluate
    calls = []

    def stop_at_second(self, point, progress=None):
        calls.append(point)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, point, progress)

    monkeypatch.setattr(CM.ChuteModel, "evaluate", stop_at_second)
    try:
        return _fit(capsys, argv)
    finally:
        monkeypatch.setattr(CM.ChuteModel, "evaluate", real)


def _as_older_format(path, copy, fmt, edit):
    """A copy of the fit's run file `path` as format `fmt`: its settings (a dict) changed in
    place by `edit`. Returns the copy's path."""
    import shutil

    import h5py
    shutil.copyfile(path, copy)
    with h5py.File(copy, "a") as f:
        settings = json.loads(f.attrs["settings"])
        edit(settings)
        f.attrs.update(format=fmt, settings=json.dumps(settings))
    return str(copy)


def test_members_not_steady_run_further_windows_measured_on_the_last(monkeypatch):
    """The extension rule (ChuteSetup.max_extensions) on scripted verdicts: only the members
    still not steady run again, each measured on its last window, at most that many times."""
    from calibrate.setup import ChuteSetup
    targets = FlowRuleTargets([24.0, 26.0], [7.0, 7.0], np.ones(2))
    setup = ChuteSetup(seeds=(0, 1), develop_steps=300, relax_steps=100, average_steps=200, sample_every=100,
                       max_extensions=2)

    verdicts = {0: ["steady"], 1: ["transient", "steady"], 2: ["transient", "transient", "transient"],
                3: ["accelerating", "steady"]}
    calls = []

    def scripted(self, chutes, n_steps):
        calls.append(([c.j for c in chutes], n_steps))
        k = len([1 for members, _ in calls if chutes[0].j in members]) - 1
        return [(np.full(2, 10.0 * c.j + len(calls)), verdicts[c.j][min(k, len(verdicts[c.j]) - 1)], "why",
                 _State()) for c in chutes], 5

    monkeypatch.setattr(CM.ChuteModel, "_run", scripted)
    monkeypatch.setattr(CM, "with_parameters", lambda params, point: params)
    model = CM.ChuteModel(targets, setup, [7.0], [[24.0, 26.0]], [[_Member(j) for j in range(4)]], 0)
    ev = model.evaluate({"mu": 0.5})
    # one ensemble of all four, then the three not steady, then the one still not
    assert calls == [([0, 1, 2, 3], 500), ([1, 2, 3], 200), ([2], 200)]
    # member j measured on its last run (the call number is in its window's value)
    last = {0: 1, 1: 2, 2: 3, 3: 2}
    values = {j: 10.0 * j + last[j] for j in range(4)}
    np.testing.assert_allclose(ev.mean_vx, [(values[0] + values[2]) / 2, (values[1] + values[3]) / 2])
    np.testing.assert_allclose(ev.per_seed, [[values[0], values[1]], [values[2], values[3]]])  # (seeds, rows)
    assert ev.steady.tolist() == [False, True] and ev.reasons[0] == "seed 1: transient (why)"
    assert ev.particle_steps == 5 * (500 * 4 + 200 * 3 + 200)
    assert [m.flow_time for m in model.members[0]] == [500 * 0.5, 700 * 0.5, 900 * 0.5, 700 * 0.5]
    assert ev.tau == 900 * 0.5


class _Params:
    dt = 0.5


class _State:
    step = np.zeros(())

    def replace(self, **kw):
        return self


@dataclasses.dataclass(frozen=True)
class _Member:
    """What ChuteModel.evaluate reads of a chute (the scripted `_run` stands for the engine)."""
    j: int
    flow_time: float = 0.0
    params: _Params = _Params()
    state: _State = _State()


@pytest.mark.filterwarnings("ignore:the pile did not settle")  # (2,000 settling steps: a tiny pile, on purpose)
def test_an_extended_member_ends_as_one_run_straight_through():
    """A member extended twice (ChuteSetup.max_extensions) runs and is measured as the same
    member run straight through the same steps: its last window's mean, flow time, state."""
    from calibrate.setup import ChuteSetup
    targets = FlowRuleTargets([24.0], [7.0], np.ones(1))
    kw = dict(lx=4.0, ly=4.0, seeds=(0, 1), material=dict(k_n=2e5, dt=2e-4), settle_steps=2000, relax_steps=1000,
              average_steps=2000, sample_every=200)
    extended = CM.ChuteModel.build(targets, ChuteSetup(develop_steps=2000, max_extensions=2, **kw), {"mu": 0.5})
    straight = CM.ChuteModel(targets, ChuteSetup(develop_steps=6000, **kw), extended.heights, extended.angles,
                             [list(m) for m in extended.members], extended.settle_particle_steps)
    a, b = extended.evaluate({"mu": 0.5}), straight.evaluate({"mu": 0.5})
    assert not a.steady[0] and "transient" in a.reasons[0]  # 1.6 tau of flow: not steady, so extended twice
    assert a.mean_vx.tolist() == b.mean_vx.tolist() and a.sem.tolist() == b.sem.tolist()
    assert a.particle_steps == b.particle_steps and a.tau == b.tau == 8000 * 2e-4
    for x, y in zip(extended.members[0], straight.members[0]):
        assert x.flow_time == y.flow_time
        np.testing.assert_array_equal(np.asarray(x.state.position), np.asarray(y.state.position))


def test_interrupted_fit_resumed_equals_the_uninterrupted_fit(capsys, tmp_path, monkeypatch):
    data = _write(tmp_path, "theta_deg,h,mean_vx\n24,7,0.5\n26,7,1.0\n")
    whole = str(tmp_path / "whole.h5")
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--data", data, *TINY, "--max-iterations", "2",
                                 "--out", whole, "--json"])
    assert rc == 0, err
    ref = json.loads(out.strip().splitlines()[-1])
    assert ref["iterations"] == 2 and ref["simulations"] == 8 and len(ref["loss_history"]) == 2
    assert set(ref) >= {"mu", "iterations", "simulations", "particle_steps", "loss_history", "predicted",
                        "uncertainty", "uncertainty_dof", "interval_95", "converged"}
    assert not ref["converged"] and not ref["predicted"][0]["steady"]  # 0.4 tau of flow: never steady
    assert (ref["uncertainty"]["mu"] is None) == (not ref["identifiable"]["mu"])
    assert ref["uncertainty_dof"] == 1 and (ref["interval_95"]["mu"] is None) == (ref["uncertainty"]["mu"] is None)

    part = str(tmp_path / "part.h5")
    rc, out, err = _interrupted(capsys, monkeypatch, ["calibrate", "flow-rule", "--data", data, *TINY,
                                                      "--max-iterations", "2", "--out", part])
    assert rc == 130 and f"continue with jaxdem calibrate flow-rule --resume {part}" in err, err
    # the same file as the oldest format this version reads (2: one probe, max_step and bounds
    # for every fitted name, no restitution_wall setting; with mu alone fitted there are no
    # impacts, so what this checks is the plain settings): it resumes to the same fit
    def one_for_all(settings):
        assert settings.pop("restitution_wall") is False
        settings.update(probe=settings["probe"]["mu"], max_step=settings["max_step"]["mu"],
                        bounds=list(settings["bounds"]["mu"]))

    old = _as_older_format(part, tmp_path / "format2.h5", 2, one_for_all)
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", old, "--json"])
    assert rc == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    for key in ("mu", "mu_history", "loss_history", "predicted", "uncertainty", "particle_steps"):
        assert res[key] == ref[key], key
    rc, out, err = _fit(capsys, ["plot", part])
    assert rc == 2 and "the fit has not ended" in err
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", part, "--lx", "5"])
    assert rc == 2 and "--lx cannot apply" in err
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", part, "--json"])
    assert rc == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    for key in ("mu", "mu_history", "loss_history", "predicted", "uncertainty", "particle_steps", "warm_start"):
        assert res[key] == ref[key], key
    cut = tmp_path / "cut.h5"
    cut.write_bytes((tmp_path / "part.h5").read_bytes()[:5000])
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", str(cut)])
    assert rc == 2 and "truncated or corrupt" in err and len(err.strip().splitlines()) == 1, err
    rc, out, err = _fit(capsys, ["plot", part, "--json"])
    assert rc == 0 and all(os.path.getsize(p) > 0 for p in json.loads(out.strip())["figures"])
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", part, "--json"])
    assert rc == 0 and "finished fit" in err and json.loads(out.strip().splitlines()[-1])["mu"] == ref["mu"]



def test_interrupted_joint_fit_of_an_older_format_resumes_to_the_uninterrupted_fit(capsys, tmp_path, monkeypatch):
    """`--fit mu,gamma_n` with impacts of two spheres (one seed, two iterations),
    interrupted in its second evaluation, its run file rewritten as format 3 (before
    `restitution_wall`: the impacts read as two spheres', which these are): `--resume`
    gives the uninterrupted fit's every key (checked to fail when a missing
    `restitution_wall` reads as impacts on a wall: m_eff = m, not m/2, scores the second
    iteration's impact rows otherwise, and its loss differs)."""
    data = _write(tmp_path, "theta_deg,h,mean_vx\n24,7,0.5\n26,7,1.0\n")
    impacts = _write(tmp_path, "v_normal,e_n\n0.5,0.8\n1.0,0.8\n", "impacts.csv")
    one_seed = [*TINY[:TINY.index("--seeds")], "--seeds", "0", *TINY[TINY.index("--seeds") + 2:]]
    argv = ["calibrate", "flow-rule", "--data", data, *one_seed, "--fit", "mu,gamma_n", "--restitution", impacts,
            "--max-iterations", "2"]
    whole = str(tmp_path / "whole.h5")
    rc, out, err = _fit(capsys, [*argv, "--out", whole, "--json"])
    assert rc == 0, err
    ref = json.loads(out.strip().splitlines()[-1])
    assert ref["iterations"] == 2 and ref["gamma_n_history"][1] != ref["gamma_n_history"][0]
    part = str(tmp_path / "part.h5")
    rc, out, err = _interrupted(capsys, monkeypatch, [*argv, "--out", part])
    assert rc == 130 and f"--resume {part}" in err, err

    def before_wall_impacts(settings):
        assert settings.pop("restitution_wall") is False

    old = _as_older_format(part, tmp_path / "format3.h5", 3, before_wall_impacts)
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", old, "--json"])
    assert rc == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    for key in ("mu", "gamma_n", "mu_history", "gamma_n_history", "loss_history", "predicted",
                "predicted_restitution", "uncertainty", "particle_steps", "converged"):
        assert res[key] == ref[key], key


FLOW_CLI_BAD = [
    (["--fit", "mu,gamma_n"], "--fit gamma_n needs restitution data beside the flows: --restitution CSV"),
    (["--fit", "gamma_n", "--restitution", "r.csv"], "--fit gamma_n alone: the flows do not fix it"),
    (["--restitution", "r.csv"], "--restitution is read only to fit gamma_n"),
    (["--fit", "mu", "--restitution-wall"], "--restitution-wall says how the --restitution impacts were made"),
    (["--fit", "mu,gamma_n", "--restitution", "r.csv", "--bounds", "gamma_n=0:5000"],
     "--bounds gamma_n: highest 5000 is above 833.3, the largest gamma_n the --dt 0.0002 allows"),
    (["--fit", "mu,gamma_n", "--restitution", "r.csv", "--init", "mu=0.5,gamma_n=0"],
     "--fit gamma_n from 0: give its scale, --probe gamma_n=VALUE --max-step gamma_n=VALUE"),
    (["--bounds", "mu=0.1"], "--bounds mu must satisfy 0 <= lowest < highest"),
    (["--probe", "mu_roll=0.1"], "--probe must be name=VALUE[,name=VALUE] of the fitted mu, each once"),
    (["--max-step", "-1"], "--max-step must be > 0"),
    (["--probe", "x"], "--probe must be one number (or name=VALUE[,name=VALUE])"),
    (["--fit", "mu,mu"], "--fit: give each of mu, mu_roll, gamma_n at most once"),
    (["--fit", "mu_roll"], "--fit mu_roll needs rolling resistance: --rolling sds"),
    (["--frictionless"], "--frictionless: a flow-rule fit needs friction"),
    (["--rolling", "sds", "--k-roll", "1", "--gamma-roll", "0", "--fit", "mu_roll"],
     "--fit mu_roll needs a start value"),
    (["--init", "mu_roll=0.1"], "--init must be name=VALUE[,name=VALUE] of the fitted mu"),
    (["--init", "mu=5"], "--init mu must be in the --bounds [0.02, 2]"),
    (["--mu", "3"], "--mu (the start of --fit mu) must be in the --bounds [0.02, 2], got 3"),
    (["--init", "k_n=3"], "--init must be name=VALUE[,name=VALUE] of the fitted mu, each once"),
    (["--bounds", "0.5,0.1"], "--bounds must satisfy 0 <= lowest < highest"),
    (["--average-steps", "1000", "--sample-every", "200"], "must be at least 10 --sample-every"),
    (["--relax-steps", "1500"], "--relax-steps (1500) must be a multiple of --sample-every (1000)"),
    (["--dt", "0.01"], "dt"),
]


@pytest.mark.parametrize("extra, message", FLOW_CLI_BAD)
def test_cli_flow_rule_refuses_bad_input_in_one_line(capsys, tmp_path, extra, message):
    data = _write(tmp_path, "theta_deg,h,mean_vx\n24,10,1.0\n")
    _write(tmp_path, "v_normal,e_n\n1.0,0.8\n", "r.csv")
    extra = [str(tmp_path / x) if x == "r.csv" else x for x in extra]
    rc, out, err = _fit(capsys, ["calibrate", "flow-rule", "--data", data, "--out", str(tmp_path / "f.h5"), *extra])
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "f.h5").exists()


def test_cli_flow_rule_help_does_not_offer_what_it_refuses(capsys):
    assert main(["calibrate", "flow-rule", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--frictionless" not in text and "--restitution CSV" in text and "--stop-rate" in text


def test_cli_flow_rule_refuses_files_it_cannot_use(capsys, tmp_path):
    stops = _write(tmp_path, "theta_deg,h,mean_vx,h_stop\n24,10,1.0,\n2,,,5\n")
    rc, _, err = _fit(capsys, ["calibrate", "flow-rule", "--data", stops, "--out", str(tmp_path / "f.h5")])
    assert rc == 2 and "--stop-margin 3: the ramp of h_stop row 1 (theta_deg = 2) would leave (0, 90)" in err
    twice = _write(tmp_path, "theta_deg,h,mean_vx,h_stop\n24,10,1.0,\n22,,,5\n22,,,5\n", "twice.csv")
    rc, _, err = _fit(capsys, ["calibrate", "flow-rule", "--data", twice, "--out", str(tmp_path / "f.h5")])
    assert rc == 2 and "h_stop row 2: theta_deg = 22, h_stop = 5 repeats h_stop row 1" in err
    data = _write(tmp_path, "theta_deg,h,mean_vx\n24,10,1.0\n", "ok.csv")
    taken = tmp_path / "taken.h5"
    taken.write_text("x")
    rc, _, err = _fit(capsys, ["calibrate", "flow-rule", "--data", data, "--out", str(taken)])
    assert rc == 2 and "exists: pass --overwrite" in err and taken.read_text() == "x"
    rc, _, err = _fit(capsys, ["calibrate", "flow-rule", "--resume", str(taken)])
    assert rc == 2 and "not an HDF5 file" in err
    rc, _, err = _fit(capsys, ["calibrate", "flow-rule"])
    assert rc == 2 and "--data CSV is required" in err


# ---------------------------------------------------------------- gamma_n from impacts beside the flows
def _hooke_e_n(gamma_n, k_n=2e5, m_eff=0.5):
    """Closed form of a Hooke impact of unit spheres (m_eff = 1/2 for a pair, 1 on a wall):
    omega_0 = sqrt(k_n / m_eff), zeta = gamma_n / (2 omega_0), e_n = exp(-pi zeta / sqrt(1 - zeta^2))
    and d ln e_n / d gamma_n = -pi (1 - zeta^2)^(-3/2) / (2 omega_0)."""
    omega_0 = math.sqrt(k_n / m_eff)
    zeta = gamma_n / (2.0 * omega_0)
    return (math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta ** 2)),
            -math.pi * (1.0 - zeta ** 2) ** -1.5 / (2.0 * omega_0))


@pytest.mark.parametrize("wall", [False, True])
def test_restitution_rows_match_the_closed_form_and_finite_differences(wall):
    """The exact rows of a joint fit, impacts of two spheres or on a wall: e_n and the
    residual's slope in gamma_n against the Hooke closed form at the impact's m_eff (to
    the collision's resolution, 1e-4) and central differences (the slope is the automatic
    derivative of the simulated residual: 1e-6); mu's column is exactly zero (a normal
    impact has no friction); finite at gamma_n = 0."""
    from calibrate.restitution_rows import RestitutionRows
    from calibrate.targets import Restitution
    data, sigma = np.array([0.8, 0.75]), np.array([0.01, 0.02])
    rows = RestitutionRows(Restitution(v_normal=[0.5, 2.0], e_n=data, sigma_e_n=sigma),
                           dict(k_n=2e5, gamma_n=50.0, normal="hooke", limit_damping=False), MG, wall=wall)
    out = rows({"mu": 0.5, "gamma_n": 60.0})
    e, dlog = _hooke_e_n(60.0, m_eff=1.0 if wall else 0.5)
    assert out["separated"] and np.allclose(out["predicted"]["e_n"], e, rtol=1e-4)
    assert np.allclose(out["residuals"], np.log(e / data) * data / sigma, rtol=1e-3)
    jac = np.asarray(out["jacobian"])
    assert np.all(jac[:, 0] == 0.0) and np.allclose(jac[:, 1], dlog * data / sigma, rtol=1e-3)
    h = 1e-3
    fd = (np.asarray(rows({"mu": 0.5, "gamma_n": 60.0 + h})["residuals"])
          - np.asarray(rows({"mu": 0.5, "gamma_n": 60.0 - h})["residuals"])) / (2 * h)
    assert np.allclose(jac[:, 1], fd, rtol=1e-6)
    at_zero = rows({"mu": 0.5, "gamma_n": 0.0})
    assert np.all(np.isfinite(at_zero["jacobian"])) and np.allclose(at_zero["predicted"]["e_n"], 1.0, atol=1e-4)


STOP_RAMP = ["--stop-margin", "1", "--stop-rate", "5"]  # 0.4 tau of ramp: plumbing, not physics


def test_cli_fits_rolling_friction_and_gamma_n_beside_friction(capsys, tmp_path):
    """`--fit mu,mu_roll,gamma_n` with `--rolling sds`, `--restitution --restitution-wall`
    and an h_stop row, end to end (one seed, two iterations): the first step probes mu
    while the impact rows move gamma_n to the closed-form value of their e_n on a wall
    (m_eff = m; one Gauss-Newton step on the log residual), the second proposes the probe
    of mu_roll; the histories, the verdicts
    withheld, the impacts and the stop angle reported; the members in the run file (the
    h_stop row's too, at the top of its ramp) carry the rolling model and the evaluated
    point, and the run file keeps the impact table and each iteration's exact rows, which
    the rows rebuilt from it (as --resume does) reproduce."""
    from calibrate import fitfile
    from calibrate.restitution_rows import RestitutionRows
    data = _write(tmp_path, "theta_deg,h,mean_vx,h_stop\n24,7,0.5,\n26,7,1.0,\n22,,,7\n")  # one pile size
    impacts = _write(tmp_path, "v_normal,e_n\n0.5,0.8\n1.0,0.8\n", "impacts.csv")
    out = str(tmp_path / "joint.h5")
    one_seed = [*TINY[:TINY.index("--seeds")], "--seeds", "0", *TINY[TINY.index("--seeds") + 2:]]
    rc, stdout, err = _fit(capsys, ["calibrate", "flow-rule", "--data", data, *one_seed, "--fit", "mu,mu_roll,gamma_n",
                                    "--rolling", "sds", "--k-roll", "1000", "--gamma-roll", "0", "--restitution",
                                    impacts, "--restitution-wall", "--init", "mu=0.5,mu_roll=0.1", *STOP_RAMP,
                                    "--max-iterations", "2", "--out", out, "--json"])
    assert rc == 0, err
    res = json.loads(stdout.strip().splitlines()[-1])
    assert res["fit"] == ["mu", "mu_roll", "gamma_n"] and res["mu_roll_history"] == [0.1, 0.1]
    assert res["mu_history"][0] == 0.5 and abs(res["mu_history"][1] - 0.5) == pytest.approx(0.1)
    assert res["uncertainty"] == {"mu": None, "mu_roll": None, "gamma_n": None} and not res["converged"]
    assert "dV/dmu_roll not measured yet" in res["reason"]
    lo, hi = 1.0, 200.0  # gamma_n whose e_n is 0.8 on a wall (63.4; a pair's would be 89.7), by bisection
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _hooke_e_n(mid, m_eff=1.0)[0] > 0.8 else (lo, mid)
    assert res["gamma_n_history"][0] == 50.0 and res["gamma_n_history"][1] == pytest.approx(lo, rel=2e-3)
    assert [r["e_n_measured"] for r in res["predicted_restitution"]] == [0.8, 0.8]
    assert res["predicted_restitution"][0]["e_n"] == pytest.approx(0.8, abs=2e-3)
    stop = res["predicted_h_stop"][0]
    assert stop["theta_deg"] == 22 and stop["h_stop"] == 7 and 21 - 1e-9 <= stop["theta_stop"] <= 23 + 1e-9
    assert stop["stopped"] == (stop["reason"] is None) and res["simulations"] == 6
    settings, setup, _, restitution, evaluations, summary, read_model = fitfile.read(out)
    model = read_model()
    assert model.stops.evaluations == 2 and [c.config.theta for c in model.stops.members[0]] == [23.0]
    for c in model.members[0] + model.stops.members[0]:
        assert c.scene.rolling == "sds" and float(c.params.rolling.mu_roll) == pytest.approx(0.1)
        assert float(c.params.tangential.mu) == pytest.approx(res["mu"])
        assert float(c.params.normal.gamma_n) == pytest.approx(res["gamma_n"])
    assert settings["bounds"]["gamma_n"] == [0.0, pytest.approx(1.0 / 6.0 / 2e-4)]
    assert settings["probe"]["gamma_n"] == pytest.approx(5.0) and summary["gamma_n"] == res["gamma_n"]
    assert settings["restitution_wall"] is True
    rows = RestitutionRows(restitution, setup.material, settings["fit"], wall=settings["restitution_wall"])
    for ev in evaluations:
        assert rows(ev.point)["residuals"] == pytest.approx(ev.exact["residuals"], rel=1e-12)
        assert ev.per_seed.shape == (1, 3) and ev.per_seed[0].tolist() == ev.mean_vx.tolist()  # flows, then stop
    # the same file as format 3 (before impacts on a wall: no restitution_wall setting) reads as
    # impacts of two spheres
    older = _as_older_format(out, tmp_path / "format3.h5", 3, lambda settings: settings.pop("restitution_wall"))
    assert fitfile.read(older)[0]["restitution_wall"] is False


def test_setup_base_seed_puts_every_seed_on_one_base_and_survives_the_run_file():
    """ChuteSetup.base_seed: the members of both seeds share every base grain (and differ in
    the fill); it round-trips through the run file's JSON, and a setup stored before the
    field existed reads back as None (each seed its own base)."""
    from calibrate.setup import ChuteSetup
    targets = FlowRuleTargets([24.0], [7.0], np.ones(1))
    kw = dict(lx=4.0, ly=4.0, seeds=(0, 1), polydispersity=0.1, material=dict(k_n=2e5, dt=2e-4), settle_steps=0)

    def members(setup):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no settling steps: not settled, on purpose
            m = CM.ChuteModel.build(targets, setup, {"mu": 0.5}).members[0]
        return [(np.asarray(c.state.position)[np.asarray(c.state.frozen)],
                 np.asarray(c.state.position)[~np.asarray(c.state.frozen)]) for c in m]
    (base0, fill0), (base1, fill1) = members(ChuteSetup(base_seed=7, **kw))
    np.testing.assert_array_equal(base0, base1)
    assert np.abs(fill0 - fill1).max() > 0.1
    (own0, _), (own1, _) = members(ChuteSetup(**kw))
    assert own0.shape == own1.shape and np.abs(own0 - own1).max() > 0.1  # default: each seed its own base
    setup = ChuteSetup(base_seed=7, **kw)
    assert ChuteSetup.from_json(setup.to_json()) == setup
    old = json.loads(setup.to_json())
    del old["base_seed"]
    assert ChuteSetup.from_json(json.dumps(old)).base_seed is None
