"""Steady chute flow: the physics checks of issue #3 in a flow that runs in the test.

The pile (10 x 5 d, h = 10, 554 grains on a rough base, reference grain, theta = 24)
starts from the state `experiments/steady_chute.py` stored after a 100 tau spin-up from
rest (the flow takes ~50 tau to develop, beyond a CI test). The test runs 20 tau of flow
itself and checks, over that run: the flow is steady (stated criterion below); the bulk
stress ratio -sigma_xz / sigma_zz equals tan(theta) within 3% (momentum balance in
steady flow); the bulk packing fraction is uniform with depth; sigma_zz equals the
weight per area of the grains above. The flow is chaotic: another machine's round-off
gives another realisation, for which the 3% check is not guaranteed at this size
(README, known limitations; in throwaway runs with perturbed starting velocities it
held for 3 of 3 realisations from this state, with margins down to 0.25%).
"""
import json
import os

import numpy as np
import pytest

from jaxdem import chute as CH
from jaxdem import io
from jaxdem import measure as M

FIXTURE = os.path.join(os.path.dirname(__file__), "data", "steady_chute.h5")


@pytest.fixture(scope="module")
def steady_run():
    scene, params, state = io.load_checkpoint(FIXTURE)
    meta = io.read_run(FIXTURE)["meta"]
    config = CH.ChuteConfig(**json.loads(meta["config"]))
    chute = CH.Chute(config, scene, params, state, float(meta["z_base"]))
    # 20 tau in 100 samples; profiles averaged over all of them; 5 windows of 4 tau
    return chute, CH.run_chute(chute, 200_000, sample_every=2000, average_last=1.0)


def test_steady_flow_regime(steady_run):
    """Steady by `measure.flow_regime` with rtol = 10% over 4 tau windows: in steady
    flow this pile's window means fluctuate by up to ~7% (a throwaway LAMMPS run of the
    same pile size over 200 tau: every set of three consecutive 4-10 tau windows was
    within 10%; 5% held for 80-90% of them), so the default 5% would flag noise as
    unsteadiness."""
    chute, res = steady_run
    series, window = res["series"]["mean_vx"], res["window"]
    assert M.flow_regime(series, window, rtol=0.10) == "steady", M.window_means(series, window)
    assert res["mean_vx"] > 0.5  # it flows


def test_steady_flow_stress_ratio_is_tan_theta(steady_run):
    """Momentum balance along x and z for the grains above a plane, time-averaged over
    a steady run: -sigma_xz / sigma_zz = tan(theta) (3%, issue #3)."""
    chute, res = steady_run
    tan = np.tan(np.deg2rad(chute.config.theta))
    assert np.isfinite(res["stress_ratio"])
    np.testing.assert_allclose(res["stress_ratio"], tan, rtol=0.03)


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
    # mass per slab from phi (unit density of grain matter, m = rho pi d^3/6 with rho = 6/pi)
    mass = prof["phi"] * dz * (6.0 / np.pi)
    above = np.cumsum(mass[::-1])[::-1] - 0.5 * mass  # mass above each slab centre, per area
    weight = np.cos(np.deg2rad(chute.config.theta)) * above
    _, surface = M.pile_extent(prof)
    bulk = M.bulk_slice(prof, 0.0, surface, margin=2.0)
    np.testing.assert_allclose(prof["sigma_zz"][bulk], weight[bulk], rtol=0.05)
