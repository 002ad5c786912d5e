"""LAMMPS interop: frozen grains with their own mass in contacts (`Scene(frozen_mass="own")`, a LAMMPS
group that is not integrated and not frozen) against the default infinite mass (`fix
freeze`): a unit sphere hitting a frozen unit sphere head-on rebounds with the closed
form of its own equation of motion, m delta'' = -k delta - gamma m_eff delta' with
m_eff = 1/2 (rate beta = gamma m_eff / (2 m), t_c = pi / sqrt(k/m - beta^2),
e_n = exp(-beta t_c)); the frozen sphere does not move; run files keep the option."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import io

jax.config.update("jax_enable_x64", True)
K, GAMMA = 2e5, 50.0


def closed_form(m_eff):
    beta = GAMMA * m_eff / 2.0
    t_c = math.pi / math.sqrt(K - beta ** 2)
    return math.exp(-beta * t_c)


@pytest.mark.parametrize("frozen_mass, m_eff", [("infinite", 1.0), ("own", 0.5)])
def test_restitution_against_a_frozen_grain(frozen_mass, m_eff):
    scene = jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", friction=False, frozen_mass=frozen_mass,
                     contact_edges="window", neighbor_method="all_pairs")
    t_c = math.pi / math.sqrt(K)
    params = jd.make_params(scene, k_n=K, gamma_n=GAMMA, dt=t_c / 200, gravity=(0.0, 0.0, 0.0), dtype=jnp.float64)
    x = np.array([[3.0, 5.0, 5.0], [4.0 + 1e-3, 5.0, 5.0]])
    state = jd.init_state(scene, params, x, 0.5, velocity=np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]),
                          frozen=np.array([False, True]), dtype=jnp.float64)
    final, _ = jd.rollout(scene, params, state, 800)
    e_n = -float(final.velocity[0, 0])
    assert e_n == pytest.approx(closed_form(m_eff), abs=2e-4)
    assert abs(closed_form(1.0) - closed_form(0.5)) > 0.05  # the two options differ measurably
    np.testing.assert_array_equal(np.asarray(final.position[1]), x[1])  # not integrated
    assert io.scene_from_json(io.scene_to_json(scene)).frozen_mass == frozen_mass


def test_frozen_pairs_never_interact_and_bad_option_refused():
    scene = jd.Scene(box=(10.0, 10.0, 10.0), boundary="free", friction=False, frozen_mass="own",
                     neighbor_method="all_pairs")
    params = jd.make_params(scene, gravity=(0.0, 0.0, 0.0))
    x = np.array([[3.0, 5.0, 5.0], [3.9, 5.0, 5.0]])  # overlapping by 0.1 d, both frozen
    state = jd.init_state(scene, params, x, 0.5, frozen=np.array([True, True]), overlap_tolerance=0.2)
    assert float(jnp.max(jnp.abs(state.force))) == 0.0
    with pytest.raises(ValueError, match="frozen_mass must be 'infinite' or 'own'"):
        jd.Scene(frozen_mass="finite")


def test_chute_option_reaches_the_run_file(tmp_path, capsys):
    from jaxdem.app.cli import main
    out = tmp_path / "c.h5"
    assert main(["chute", "--base", "ordered", "--frozen-mass", "own", "--lx", "4", "--ly", "4", "--height", "3",
                 "--settle-steps", "2000", "--steps", "500", "--sample-every", "500", "--out", str(out), "--quiet",
                 "--json"]) == 0
    capsys.readouterr()
    scene, _, state = io.load_checkpoint(out)
    assert scene.frozen_mass == "own" and bool(np.any(np.asarray(state.frozen)))


def test_chute_from_lammps_data_continues_the_written_pile(tmp_path, capsys):
    """A built chute written as a LAMMPS data file (`io.write_lammps_data`: type 2 =
    frozen) and read back by `chute.from_lammps_data` is the same pile: same scene, base
    surface and grains (masses through the density to round-off), and 500 steps of it
    agree to 1e-9 d with the built pile started afresh from its arrays (a data file holds
    no contact history); `jaxdem chute --from-data` runs it; a missing type is refused."""
    from jaxdem.app.cli import main
    from jaxdem.scenes import chute as CH
    with pytest.warns(UserWarning, match="did not settle"):  # a moving pile: a harder test of the transfer
        built = CH.build(CH.ChuteConfig(theta=24.0, height=3.0, lx=4.0, ly=4.0, base="ordered"), dt=2e-4,
                         settle_steps=2000, dtype=jnp.float64)
    path = tmp_path / "pile.data"
    io.write_lammps_data(path, built.state, built.scene)
    read = CH.from_lammps_data(path, 2, 24.0, dt=2e-4, dtype=jnp.float64)
    assert read.scene.replace(box=built.scene.box) == built.scene
    assert read.z_base == pytest.approx(built.z_base, abs=1e-12)
    np.testing.assert_array_equal(np.asarray(read.state.position), np.asarray(built.state.position))
    np.testing.assert_array_equal(np.asarray(read.state.frozen), np.asarray(built.state.frozen))
    np.testing.assert_allclose(np.asarray(read.params.gravity), np.asarray(built.params.gravity), rtol=1e-15)
    # a data file holds no contact history and no earlier forces (as LAMMPS's read_data):
    # the same pile started afresh from the built state's arrays is the reference
    st = built.state
    fresh = jd.init_state(built.scene, built.params, st.position, st.radius, mass=st.mass, velocity=st.velocity,
                          angular_velocity=st.angular_velocity, frozen=st.frozen, dtype=jnp.float64)
    a, _, _ = jd.run(built.scene, built.params, fresh, 500, chunk=500)
    b, _, _ = jd.run(read.scene, read.params, read.state, 500, chunk=500)
    np.testing.assert_allclose(np.asarray(b.position), np.asarray(a.position), rtol=0, atol=1e-9)
    out = tmp_path / "c.h5"
    assert main(["chute", "--from-data", str(path), "--frozen-type", "2", "--theta", "24", "--dt", "2e-4",
                 "--steps", "500", "--sample-every", "500", "--out", str(out), "--quiet", "--json", "--float64"]) == 0
    capsys.readouterr()
    assert main(["chute", "--from-data", str(path), "--frozen-type", "3", "--out", str(tmp_path / "d.h5")]) == 2
    assert "--frozen-type 3: no atom of that type" in capsys.readouterr().err
    assert main(["chute", "--from-data", str(path), "--frozen-type", "2", "--lx", "5",
                 "--out", str(tmp_path / "d.h5")]) == 2
    assert "--lx has no effect with --from-data" in capsys.readouterr().err
