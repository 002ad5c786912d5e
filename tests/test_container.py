"""Packings poured into a container (`jaxdem.scenes.container`, `jaxdem pack`): a small
box pile settles by the stated criterion with no grain lost and shallow overlaps, its
numbers agree with the analysis run on the stored state, a run stopped early is not
called settled, and a silo keeps its grains inside the wall."""
import json
import math

import h5py
import numpy as np
import pytest

from jaxdem import analysis as A
from jaxdem import io
from jaxdem.app.cli import main
from jaxdem.scenes import container as P

SOFT = ["--k-n", "2e4", "--gamma-n", "200", "--dt", "5e-4"]  # t_c = 0.018 tau: settles in ~20 tau


def _max_overlap(x, r):
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.eye(len(x)) * 1e9
    return float(np.max(r[:, None] + r[None] - d))


def test_box_pack_settles_and_reports(tmp_path, capsys):
    out = tmp_path / "pack.h5"
    assert main(["pack", "--n", "120", "--lx", "4", "--ly", "4", *SOFT, "--max-steps", "60000", "--out", str(out),
                 "--json", "--quiet", "--float64"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("n", "phi", "z_mean", "z_mean_no_rattlers", "rattler_fraction", "plastic_fraction", "pz",
                "ke_per_grain", "settled", "time_tau"):
        assert key in res, key
    assert res["settle_threshold"] == pytest.approx(0.4 * 0.5 / 2e4)  # 0.4 (m g)^2 / (2 k_n), Hooke
    assert res["settled"] and res["ke_per_grain"]["translational"] < res["settle_threshold"], res["settled_reason"]
    assert res["n"] == 120 and sum(res["pz"]) == 120
    scene, params, state = io.load_checkpoint(out)
    x, r = np.asarray(state.position), np.asarray(state.radius)
    assert np.all(x[:, 2] > 0) and np.all((x[:, :2] >= 0) & (x[:, :2] <= 4))  # nothing lost
    assert _max_overlap(x, r) < 0.01  # m g h / k_n ~ 3e-4 d per layer load: soft but shallow
    co = A.coordination(A.contact_network(scene, params, state), np.asarray(state.frozen), k_min=2)
    assert co["z_mean"] == pytest.approx(res["z_mean"]) and co["pz"].tolist() == res["pz"]
    assert 3.5 < res["z_mean_no_rattlers"] < 7 and 0.5 < res["phi"] < 0.66  # a loose frictional packing
    with h5py.File(out, "r") as f:
        assert f.attrs["job"] == "pack" and json.loads(f["final"].attrs["summary"])["settled"]
    assert main(["plot", str(out), "--json"]) == 0  # P(z), g(r), P(f), P(zeta), phi(z) from the stored state
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["figures"]
    assert [p.endswith("pack_pack.png") for p in figures] == [True]
    assert open(figures[0], "rb").read(8) == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("normal", ["hooke", "hertz", "hertz_lammps"])
def test_weight_energy_is_the_energy_at_the_static_overlap_of_the_weight(normal):
    """weight_energy: the normal law's spring force at its static overlap equals m |g| (a
    grain of d = 2, m = 8 under |g| = 0.5: weight 4), and the energy is the work of that
    force from contact (trapezoid rule on the law's own force); Hooke's closed form
    (m g)^2 / (2 k_n)."""
    from jaxdem.params import make_params
    from jaxdem.scenes.packing import weight_energy
    k_n, weight, r_eff = 3e4, 4.0, 0.5
    scene, offsets = P._scene(P.PackConfig("box", n=4, lx=8, ly=8), 10.0, normal, True, False, "extrapolated",
                              False, None, None)
    params = make_params(scene, k_n=k_n, gravity=(0.0, 0.3, -0.4), wall_offset=offsets)
    energy = weight_energy(scene, params, np.full(3, 8.0), np.full(3, 1.0))
    law = scene.contact.normal
    delta = float(law.static_overlap(k_n, weight, r_eff))
    x = np.linspace(0.0, delta, 20001)
    prefactor = law.prefactor(x, np.ones_like(x, bool), r_eff)
    f = (1.0 if prefactor is None else np.asarray(prefactor)) * k_n * x
    assert f[-1] == pytest.approx(weight, rel=1e-12)
    assert energy == pytest.approx(np.trapezoid(f, x), rel=1e-6)
    if normal == "hooke":
        assert energy == pytest.approx(weight ** 2 / (2 * k_n), rel=1e-12)


def test_settle_threshold_default_and_given():
    """The default threshold: 0.4 x the weight energy (m g)^2 / (2 k_n), frictionless or
    frictional; a given ke is used as given; no settling step is not settled; ke <= 0 is
    refused by name."""
    config = P.PackConfig("box", n=8, lx=4, ly=4)
    for friction in (False, True):
        pack = P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, friction=friction, max_steps=0)
        assert pack.threshold == pytest.approx(0.4 * 0.5 / 2e4, rel=1e-12)
        assert not pack.settled and pack.reason == "no settling step ran (max_steps = 0)"
    assert P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, ke=3e-7, max_steps=0).threshold == 3e-7
    with pytest.raises(ValueError, match="ke must be > 0"):
        P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, ke=0.0)


def test_float32_is_refused_where_it_cannot_resolve_the_weight_overlap():
    """A unit grain's weight is an overlap of mg/k_n: 5e-5 d at k_n = 2e4 (float32's step
    eps x 17 d in the 17 d tall box of 120 grains is 2.0e-6 d: 25 steps, built), 5e-6 d
    at 2e5 (2.5 steps: refused, the message gives both numbers)."""
    config = P.PackConfig("box", n=120, lx=4, ly=4)
    P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, max_steps=0, dtype=np.float32)
    with pytest.raises(ValueError, match=r"float32 resolves positions .* overlap of 5e-06 d, .* round-off steps"):
        P.build(config, k_n=2e5, dt=1e-4, max_steps=0, dtype=np.float32)
    # compensated positions resolve the contact geometry to eps x d = 1.2e-7 d: 42 steps at
    # 2e5 (built, with the residual carried), 0.42 at 2e7 (refused)
    pack = P.build(config, k_n=2e5, dt=1e-4, max_steps=0, dtype=np.float32, compensated_positions=True)
    assert pack.scene.compensated_positions and pack.state.position_residual.dtype == np.float32
    with pytest.raises(ValueError, match=r"float32 resolves the contact geometry to 1.2e-07 d .* overlap of 5e-08 d"):
        P.build(config, k_n=2e7, gamma_n=500.0, dt=1e-5, max_steps=0, dtype=np.float32, compensated_positions=True)


def test_silo_pack_stopped_early_is_not_settled():
    pack = P.build(P.PackConfig("cylinder", n=60, diameter=4.0), k_n=2e4, gamma_n=200.0, dt=5e-4, max_steps=2000)
    m = P.measure(pack)
    assert not m["settled"] and "still" in m["settled_reason"] and "after 2000 steps" in m["settled_reason"]
    x = np.asarray(pack.state.position)
    centre = np.asarray(pack.scene.walls[1].center)
    assert np.all(np.hypot(*(x[:, :2] - centre).T) <= 2.0 - 0.5 + 0.01)  # inside the silo wall
    assert m["time_tau"] == pytest.approx(1.0) and math.isfinite(m["z_mean"])


def test_poured_silo_settles_inside_at_the_rate():
    """80 grains poured at 40 grains/tau, with a downward speed, into a silo of 4 d: all
    poured (none left parked), settled by the criterion, inside the wall, shallow
    overlaps; the pour took at least n / rate. Stopped during the pour it is not settled
    and says why; the grains still waiting are parked, not lost."""
    config = P.PackConfig("cylinder", n=80, diameter=4.0, pour_rate=40.0, pour_velocity=(-0.2, 0.2, -0.2, 0.2, -1.0))
    # the budget, not the run: the pour stops once settled. On an AVX-512 host (2026-12-24) the
    # realisation settled at 40,800 steps, its last mover one grain rolling on the top layer
    # (0.09 d/tau at 40,000 steps: KE 6.5x the threshold); on the AVX2 hosts before, within 40,000
    pack = P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, max_steps=120_000)
    m = P.measure(pack)
    x, r = np.asarray(pack.state.position), np.asarray(pack.state.radius)
    assert m["settled"], m["settled_reason"]
    assert not np.asarray(pack.state.frozen).any() and m["pour_rate"] == 40.0 and sum(m["pz"]) == 80
    centre = np.asarray(pack.scene.walls[1].center)
    assert np.all(np.hypot(*(x[:, :2] - centre).T) <= 2.0 - 0.5 + 0.01) and np.all(x[:, 2] > 0.5 - 0.01)
    assert _max_overlap(x, r) < 0.01
    assert m["time_tau"] >= 80 / 40.0
    early = P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, max_steps=1000)  # 0.5 tau: ~20 poured
    frozen = np.asarray(early.state.frozen)
    assert not early.settled and "not yet poured" in early.reason and 0 < frozen.sum() < 80
    assert f"{frozen.sum()} of 80 grains not yet poured" in early.reason
    assert np.all(np.asarray(early.state.position)[frozen, 2] < -40)  # parked below, out of the flow


def test_walled_box_poured_by_volume_fraction():
    """A box closed by side walls, poured in batches at volume fraction 0.2 of the 4 x 4 x 3
    d insertion layer (batch = int(0.2 x 48 / (pi/6)) = 18 grains, one per fall time
    sqrt(6) tau from rest): every grain inside the walls, settled; the pour took at least
    the batches' schedule, ceil(60/18) - 1 fall times."""
    config = P.PackConfig("box", n=60, lx=4.0, ly=4.0, side_walls=True, pour_fraction=0.2)
    assert int(0.2 * 48 / (np.pi / 6)) == 18
    # the budget, not the run: the pour stops once settled (two realisations were not at
    # 40,000 steps: KE 1.6e-4 and 1.4e-5 mg d per grain, 16x and 1.4x the threshold, with
    # a flat pair kernel tried on 2026-12-24 and with the slot rounding of that day)
    pack = P.build(config, k_n=2e4, gamma_n=200.0, dt=5e-4, max_steps=120_000)
    m = P.measure(pack)
    x = np.asarray(pack.state.position)
    assert m["settled"], m["settled_reason"]
    assert np.all((x[:, :2] >= 0.5 - 0.01) & (x[:, :2] <= 3.5 + 0.01)) and np.all(x[:, 2] > 0.5 - 0.01)
    assert m["time_tau"] >= 3 * np.sqrt(6.0) and m["pour_fraction"] == 0.2
    assert not pack.scene.periodic[0] and len(pack.scene.walls) == 5


def test_pack_refuses_bad_input_before_any_work(tmp_path, capsys):
    for argv, message in ((["--n", "0"], "--n must be a whole number >= 1"),
                          (["--container", "box", "--diameter", "5"], "--diameter has no effect with --container box"),
                          (["--container", "cylinder", "--lx", "5"], "--lx has no effect"),
                          (["--diameter", "2", "--container", "cylinder"], "--diameter must be >= 3"),
                          (["--dt", "0.01"], "dt must be <= t_c/5"),
                          (["--pour-velocity", "0,0,0,0,-1"], "--pour-velocity needs --pour-rate"),
                          (["--pour-rate", "5", "--pour-fraction", "0.1"], "two ways to pour: give one"),
                          (["--pour-fraction", "0.5"], "--pour-fraction must be in (0, 0.3]"),
                          (["--container", "cylinder", "--side-walls"], "--side-walls has no effect"),
                          (["--pour-rate", "-1"], "--pour-rate must be > 0"),
                          (["--settle-ke", "0"], "--settle-ke must be > 0"),
                          (["--float32"], "float32 resolves positions in this container to"),
                          (["--compensated-positions"], "--compensated-positions needs --float32"),
                          (["--container", "box", "--orifice", "3"], "--orifice has no effect"),
                          (["--container", "hopper", "--diameter", "6", "--orifice", "6"], "--orifice must be < "
                                                                                            "--diameter = 6")):
        assert main(["pack", *argv, "--out", str(tmp_path / "p.h5")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
    assert not (tmp_path / "p.h5").exists()
