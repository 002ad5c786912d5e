"""Steady chute flow: the physics checks of issue #3 in a flow that runs in the test.

The pile (10 x 5 d, h = 10, 554 grains on a rough base, reference grain, theta = 24)
starts from the state `experiments/steady_chute.py` stored after 145 tau of flow from
rest (it takes ~100 tau to develop, beyond a CI test). The test runs 30 tau of flow
itself and checks, over that run: the flow is steady (stated criterion below); the bulk
stress ratio -sigma_xz / sigma_zz equals tan(theta) within 3%, and tan(theta) less the
measured inertia of the grains above within 3% (momentum balance); the bulk packing
fraction is uniform with depth; sigma_zz equals the weight per area of the grains above.
The flow is chaotic: another machine's round-off is another realisation. Measured here
from the stored state and with its velocities perturbed by 1e-5 ... 5e-5 (six runs):
the plain ratio was 0.5, 1.6 below, 0.1 above, 0.6 below, 0.7 above and 0.6% below
tan(theta); the balance with the inertia held to 0.21, 0.18, 0.52, 0.34, 0.20 and 0.22%;
the three 10 tau window means of <v_x> (1.14-1.36 d/tau) changed by at most 8.9%
between successive windows (4.9% in the other five runs).
"""
import os

import numpy as np
import pytest


from jaxdem.app import chute_run as CR
from jaxdem import analysis as M

pytestmark = pytest.mark.slow  # ~2 min: 30 tau of flow

FIXTURE = os.path.join(os.path.dirname(__file__), "data", "steady_chute.h5")


@pytest.fixture(scope="module")
def steady_run():
    chute, _ = CR.load_chute(FIXTURE)
    # 30 tau in 100 samples; profiles averaged over all of them; 5 windows of 6 tau
    return chute, CR.run_chute(chute, 300_000, sample_every=3000, average_last=1.0)


def test_steady_flow_regime(steady_run):
    """Steady by `analysis.flow_regime` with rtol = 10% over three 10 tau windows: in
    steady flow this pile's window means fluctuate by up to ~7% (a throwaway LAMMPS run
    of the same pile size over 200 tau: every set of three consecutive 4-10 tau windows
    was within 10%; 5% held for 80-90% of them), so the default 5% would flag noise as
    unsteadiness."""
    chute, res = steady_run
    series = res["series"]["mean_vx"]
    window = len(series) // 3
    assert M.flow_regime(series, window, rtol=0.10) == "steady", M.window_means(series, window)
    assert res["mean_vx"] > 0.5  # it flows


def test_steady_flow_is_steady_by_the_run_criterion(steady_run):
    """The regime the run itself reports (`analysis.steady_flow`): steady, on its stated
    evidence: 175 tau of flow (145 before the run, from the file), about 22 flow times
    h/<v_x>; <v_x> drifted +8% +- 4% over the 30 tau (below the 10% tolerance); the
    balance -sigma_xz/sigma_zz = tan(theta) - I held and I was zero within its error
    (measured here; another machine's realisation differs)."""
    chute, res = steady_run
    assert chute.flow_time == pytest.approx(145.0, rel=1e-6)
    assert res["regime"] == "steady", res["regime_reason"]
    assert res["flow_time"] == pytest.approx(175.0, rel=1e-6)


def _mass_above(prof, dz):
    """Mass per area above each slab centre (density of grain matter 6/pi: m = 1 for d = 1)."""
    mass = prof["phi"] * dz * (6.0 / np.pi)
    return np.cumsum(mass[::-1])[::-1] - 0.5 * mass


def _x_momentum_above(state, planes):
    mobile = ~np.asarray(state.frozen)
    z = np.asarray(state.position)[mobile, 2]
    p = np.asarray(state.mass)[mobile] * np.asarray(state.velocity)[mobile, 0]
    return np.array([p[z > zk].sum() for zk in planes])


def test_steady_flow_stress_ratio_is_tan_theta(steady_run):
    """-sigma_xz / sigma_zz in the bulk = tan(theta) within 3% (issue #3), and the
    momentum balance behind it: along x and z for the grains above each bulk plane,
    averaged over the run, -sigma_xz / sigma_zz = tan(theta) - I with
    I = sum dP_x / (T A g cos(theta) sum m) the inertia of the grains above (dP_x: their
    x-momentum change over the run, from the start and end states; m: their mass per
    area A), within 3% of tan(theta). I = 0 in exactly steady flow; it is what a
    finite window of a pile that still accelerates moves the plain ratio by."""
    chute, res = steady_run
    theta = np.deg2rad(chute.config.theta)
    prof = res["profiles"]
    _, surface = M.pile_extent(prof)
    bulk = M.bulk_slice(prof, 0.0, surface)
    planes = prof["z"][bulk]
    d_p = _x_momentum_above(res["state"], planes) - _x_momentum_above(chute.state, planes)
    duration = float(res["state"].step - chute.state.step) * float(chute.params.dt)
    area = chute.config.lx * chute.config.ly
    inertia = d_p.sum() / (duration * area * np.cos(theta) * _mass_above(prof, res["dz"])[bulk].sum())
    assert np.isfinite(res["stress_ratio"])
    assert abs(res["stress_ratio"] - np.tan(theta)) < 0.03 * np.tan(theta), (res["stress_ratio"], np.tan(theta))
    assert abs(res["stress_ratio"] - (np.tan(theta) - inertia)) < 0.03 * np.tan(theta), (
        res["stress_ratio"], np.tan(theta), inertia)


def test_steady_flow_bulk_density_is_uniform(steady_run):
    """phi in every bulk slab within 0.03 of the bulk mean (Silbert 2001: uniform with depth)."""
    chute, res = steady_run
    prof = res["profiles"]
    _, surface = M.pile_extent(prof)
    bulk = M.bulk_slice(prof, 0.0, surface, margin=2.0)
    assert bulk.sum() >= 3
    np.testing.assert_allclose(prof["phi"][bulk], np.mean(prof["phi"][bulk]), atol=0.03)
    assert 0.5 < np.mean(prof["phi"][bulk]) < 0.64


def test_steady_flow_normal_stress_is_the_weight_above(steady_run):
    """sigma_zz(z) = g cos(theta) x (mass per area above z), from the same averaged
    density profile (5% in the bulk: the slab-binned mass above a plane is not exact)."""
    chute, res = steady_run
    prof = res["profiles"]
    dz = res["dz"]
    weight = np.cos(np.deg2rad(chute.config.theta)) * _mass_above(prof, dz)
    _, surface = M.pile_extent(prof)
    bulk = M.bulk_slice(prof, 0.0, surface, margin=2.0)
    np.testing.assert_allclose(prof["sigma_zz"][bulk], weight[bulk], rtol=0.05)
