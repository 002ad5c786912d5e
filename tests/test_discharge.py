"""Hopper discharge (`jaxdem.scenes.discharge`, `jaxdem discharge`) and its analysis
(`analysis.discharge_rate`, `analysis.beverloo_fit`): the rate estimator and the
Beverloo fit on series and rates with known answers; a small hopper that settles closed,
discharges when opened and conserves its grains in both modes (in = out + inside, from
the positions); bad input refused before any work."""
import json

import numpy as np
import pytest

from jaxdem import analysis as A
from jaxdem.app.cli import main
from jaxdem.scenes import container as P
from jaxdem.scenes import discharge as D
from jaxdem.scenes import insertion as I

SOFT = dict(k_n=2e4, gamma_n=200.0, dt=5e-4)  # t_c = 0.018 tau


def test_discharge_rate_of_known_series():
    t = np.arange(1, 201) * 0.1
    onset = 5.0
    c = np.where(t > onset, np.floor(3.0 * (t - onset)), 0.0)  # 3 grains/tau after a delay
    rate, sem = A.discharge_rate(t, c, transient=0.0, blocks=8)
    assert rate == pytest.approx(3.0, rel=0.03) and sem < 0.2
    linear = np.where(t > onset, 2.5 * (t - onset), 0.0)
    rate, sem = A.discharge_rate(t, linear, transient=0.3)
    assert rate == pytest.approx(2.5, rel=1e-12) and sem == pytest.approx(0.0, abs=1e-9)
    rng = np.random.default_rng(0)  # Poisson arrivals, 4 per tau: unbiased, and the error is the spread
    est = np.array([A.discharge_rate(t, np.cumsum(rng.poisson(0.4, len(t))), transient=0.0) for _ in range(400)])
    assert abs(est[:, 0].mean() - 4.0) < 3 * est[:, 0].std() / np.sqrt(400)
    assert 0.85 < est[:, 0].std() / est[:, 1].mean() < 1.2
    c = np.cumsum(rng.poisson(0.4, len(t)))
    assert np.isnan(A.discharge_rate(t[:10], c[:10])[0])  # fewer than 2 samples per block
    assert A.discharge_rate(t, np.zeros_like(t)) == (0.0, 0.0)  # nothing discharged: rate 0
    with pytest.raises(ValueError, match="transient must be in"):
        A.discharge_rate(t, c, transient=1.0)


def test_clogged_label_needs_evidence():
    t = np.arange(0, 61) * 0.1
    flowing = np.floor(2.0 * t)
    stopped = np.minimum(flowing, 7.0)  # nothing after t = 3.5
    assert A.clogged(t, flowing, 2.0) is False and A.clogged(t, stopped, 2.0) is True
    assert A.clogged(t, np.zeros_like(t), 2.0) is True  # an arch from the start
    assert A.clogged(t[:35], stopped[:35], 2.0) is None  # 3.4 tau < 2 windows: no label
    assert A.clogged(t, stopped, 3.0) is False  # the last 3 tau saw the 7th grain leave


def test_beverloo_fit_recovers_the_law():
    C, k, rho_b = 0.58, 1.5, 0.6 * 6 / np.pi
    D_o = np.array([3.0, 4.0, 5.0, 6.0, 8.0])
    W = C * rho_b * (D_o - k) ** 2.5
    fit = A.beverloo_fit(D_o, W, 0.02 * W, rho_b)
    assert fit["C"] == pytest.approx(C, rel=1e-10) and fit["k"] == pytest.approx(k, rel=1e-10)
    assert fit["chi2_dof"] == pytest.approx(0.0, abs=1e-12) and fit["points"] == 5
    rng = np.random.default_rng(1)
    noisy = W * (1 + 0.03 * rng.standard_normal(len(W)))
    fit = A.beverloo_fit(D_o, noisy, 0.03 * W, rho_b, g=1.0)
    assert abs(fit["C"] - C) < 3 * fit["C_err"] and abs(fit["k"] - k) < 3 * fit["k_err"]
    assert 0 < fit["k_err"] < 1
    for args, message in (((D_o[:1], W[:1], W[:1]), "at least 2 distinct"),
                          ((D_o, -W, W), "rates must be finite and > 0"),
                          ((D_o, W, 0 * W), "rate_sem must be finite and > 0"),
                          ((D_o, W[::-1], W), "do not grow")):
        with pytest.raises(ValueError, match=message):
            A.beverloo_fit(*args, rho_b)


@pytest.fixture(scope="module")
def hopper():
    # settling stops at the threshold; the bound is room, not the criterion: this pour settled
    # after 44,000 steps on one CPU (AVX-512) and within 40,000 on another (the trajectory is
    # chaotic, so the compiled arithmetic of each CPU gives another one)
    return P.build(P.PackConfig("hopper", n=150, diameter=6.0, orifice=3.5, half_angle=30.0), **SOFT,
                   max_steps=60_000)


def _inside_walls(pack, x):
    c = np.asarray(pack.scene.walls[1].center)
    rho = np.hypot(x[:, 0] - c[0], x[:, 1] - c[1])
    allowed = np.array([pack.config.inner_radius(max(z, 0.0), 0.0) for z in x[:, 2]])
    return rho <= allowed + 0.01


def test_hopper_settles_closed(hopper):
    assert hopper.settled, hopper.reason
    x = np.asarray(hopper.state.position)
    assert np.all(x[:, 2] > 0.5 - 0.01) and np.all(_inside_walls(hopper, x))
    assert hopper.config.cone_top == pytest.approx(1.25 / np.tan(np.radians(30.0)))


@pytest.mark.parametrize("mode", ["remove", "recycle"])
def test_discharge_conserves_grains(hopper, mode):
    run = D.discharge(hopper, 8.0, interval=0.1, mode=mode)
    m = D.measure(run, transient=0.2)
    x, n = np.asarray(run.state.position), hopper.config.n
    assert m["n_discharged"] > 10 and m["rate"] > 0 and m["conserved"] and m["clogged"] is False
    frozen = np.asarray(run.state.frozen)
    assert np.array_equal(frozen, run.parked)
    live = ~run.parked
    assert np.all(x[live, 2] >= -D.EXIT_DEPTH - 2.0) and np.all(_inside_walls(hopper, x[live]) | (x[live, 2] < 0))
    if mode == "remove":
        assert m["n_removed"] == m["n_discharged"] and m["n_inside"] == n - m["n_removed"]
        assert np.all(x[run.parked, 2] <= -I.PARK_DEPTH)  # parked out of every contact
        parked = x[run.parked]
        gaps = np.linalg.norm(parked[:, None] - parked[None], axis=-1) + 1e9 * np.eye(len(parked))
        assert gaps.min() >= I.PARK_SPACING - 1e-9
    else:
        assert m["n_inside"] == n and m["n_recycled"] == m["n_discharged"] and not run.parked.any()
    assert np.all(np.diff(run.discharged) >= 0) and run.discharged[-1] == m["n_discharged"]
    r = np.asarray(run.state.radius)
    gaps = np.linalg.norm(x[:, None] - x[None], axis=-1) - r[:, None] - r[None] + 1e9 * np.eye(n)
    assert gaps[np.ix_(live, live)].min() > -0.05  # no deep overlap, recycled grains included


def test_lining_touches_the_walls_without_overlap():
    for config in (P.PackConfig("cylinder", n=10, diameter=7.0, rough=True),
                   P.PackConfig("hopper", n=10, diameter=9.0, orifice=4.0, half_angle=35.0, rough=True)):
        w = P.lining(config, 12.0)
        gaps = np.linalg.norm(w[:, None] - w[None], axis=-1) + 1e9 * np.eye(len(w))
        assert gaps.min() >= 1.0 - 1e-9  # unit grains, none overlapping
        c = 0.5 * config.diameter + 1.0
        rho, z = np.hypot(w[:, 0] - c, w[:, 1] - c), w[:, 2]
        a = np.radians(config.half_angle)
        on_cylinder = np.isclose(rho, 0.5 * config.diameter - 0.5)
        if config.container == "hopper":  # the rest on the cone: centre 1/2 from its surface, inside
            cone = (rho - 0.5 * config.orifice) * np.cos(a) - z * np.sin(a)
            assert np.allclose(cone[~on_cylinder], -0.5) and (~on_cylinder).sum() > 20
            assert config.free_orifice == pytest.approx(4.0 - 1.0 - np.cos(a))
        else:
            assert on_cylinder.all()
        assert z.max() <= 12.0 and z.min() >= 0.5 * np.sin(a) - 1e-12
        # no gap a unit grain could pass through to the wall: neighbours along a ring within 1.5 d
        ring = on_cylinder & np.isclose(z, z[on_cylinder].max())
        phi = np.sort(np.arctan2(w[ring, 1] - c, w[ring, 0] - c))
        assert np.max(np.diff(np.append(phi, phi[0] + 2 * np.pi))) * (0.5 * config.diameter - 0.5) < 1.5


def test_rough_hopper_holds_its_lining_and_conserves_grains():
    pack = P.build(P.PackConfig("hopper", n=100, diameter=7.0, orifice=5.0, rough=True), **SOFT, max_steps=20_000)
    lining = np.asarray(pack.state.frozen)
    assert lining.sum() > 50 and not lining[:100].any()  # the mobile grains first, the lining after
    run = D.discharge(pack, 3.0, mode="remove")
    m = D.measure(run)
    assert m["conserved"] and m["n_inside"] + m["n_removed"] == 100 and m["rough"]
    np.testing.assert_array_equal(np.asarray(run.state.position)[lining], np.asarray(pack.state.position)[lining])
    assert np.array_equal(np.asarray(run.state.frozen), lining | run.parked) and not (run.parked & lining).any()


def test_discharge_cli_and_refusals(tmp_path, capsys):
    out = tmp_path / "d.h5"
    assert main(["discharge", "--n", "100", "--diameter", "5", "--orifice", "3.5", "--k-n", "2e4", "--gamma-n", "200",
                 "--dt", "5e-4", "--time", "4", "--max-steps", "30000", "--out", str(out), "--json", "--quiet",
                 "--float64"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("rate", "rate_sem", "n_discharged", "series", "n_inside", "conserved", "settled"):
        assert key in res, key
    assert res["conserved"] and len(res["series"]["time"]) == 40
    assert res["series"]["discharged"][-1] == res["n_discharged"]
    assert main(["plot", str(out), "--json"]) == 0  # discharged mass against time
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["figures"]
    assert len(figures) == 1 and open(figures[0], "rb").read(4) == b"\x89PNG"
    for argv, message in ((["--orifice", "6"], "--orifice must be < --diameter = 5"),
                          (["--half-angle", "85"], "--half-angle must be in [10, 80]"),
                          (["--time", "1"], "--time must be >= 2"),
                          (["--interval", "1e-5"], "--interval must be >= --dt"),
                          ([], "exists: pass --overwrite")):
        assert main(["discharge", "--diameter", "5", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    assert main(["pack", "--orifice", "3", "--out", str(tmp_path / "p.h5")]) == 2
    assert "--orifice has no effect with --container box" in capsys.readouterr().err
