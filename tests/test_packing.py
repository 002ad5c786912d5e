"""Packing analysis (`jaxdem.analysis.packing`) on configurations with known answers:
an FCC crystal (z = 12, g(r) shells of 12, 6, 24 neighbours, phi = pi sqrt(2) / 6 per
unit spacing), a hand-built contact network with a rattler cascade, and the friction
mobilisation of a sphere on a wall from its stored tangential spring."""
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import analysis as A

SPACING = 1.0 - 1e-4  # nearest-neighbour distance: every neighbour overlaps by 1e-4 d


def fcc(cells):
    """FCC lattice of cells^3 cubic cells (lattice constant a = sqrt(2) SPACING) filling a periodic box."""
    a = np.sqrt(2.0) * SPACING
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 3)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    return ((g[:, None, :] + basis[None]) .reshape(-1, 3) + 0.25) * a, cells * a


def test_fcc_crystal_coordination_rdf_and_packing_fraction():
    x, length = fcc(4)
    scene = jd.Scene(box=(length,) * 3, boundary="periodic", friction=False)
    params = jd.make_params(scene, gamma_n=0.0, gravity=(0.0, 0.0, 0.0))
    state = jd.init_state(scene, params, x, 0.5, overlap_tolerance=1e-3)
    net = A.contact_network(scene, params, state)
    assert len(net["pairs"]) == 6 * len(x)  # 12 neighbours each, each pair once
    np.testing.assert_allclose(net["pair_fn"], 2e5 * 1e-4, rtol=1e-3)  # k_n overlap
    co = A.coordination(net, np.zeros(len(x), bool), k_min=4)
    assert np.all(co["z"] == 12) and not co["rattler"].any() and co["z_mean_no_rattlers"] == 12.0
    assert co["pz"][12] == len(x) and co["pz"].sum() == len(x)
    assert A.isostaticity(co["z_mean_no_rattlers"], frictional=False)["excess"] == 6.0

    # g(r): neighbours within the shells around SPACING * (1, sqrt 2, sqrt 3) number 12, 6, 24
    r, g = A.radial_distribution(x, scene.box, scene.periodic, r_max=1.9, dr=0.01)
    rho = len(x) / length ** 3
    per_shell = g * rho * 4.0 / 3.0 * np.pi * ((r + 0.005) ** 3 - (r - 0.005) ** 3)
    for shell, count in ((1.0, 12), (np.sqrt(2.0), 6), (np.sqrt(3.0), 24)):
        near = np.abs(r - shell * SPACING) < 0.02
        assert per_shell[near].sum() == pytest.approx(count, rel=1e-9), shell
    assert per_shell[r < 0.95].sum() == 0.0

    # a slab of whole lattice periods holds phi = 4 (pi/6) / a^3 exactly
    a = np.sqrt(2.0) * SPACING
    phi = A.slab_packing_fraction(x, np.full(len(x), 0.5), 0.3 * a, 2.3 * a, length ** 2)
    assert phi == pytest.approx(4 * np.pi / 6 / a ** 3, rel=1e-12)


def test_rattlers_are_removed_iteratively():
    """Grains 0-3 touch each other (a tetrahedron), 0-2 also the floor, grain 4 only
    grain 3, and grain 5 is frozen and touches 3 (z = 4, 4, 4, 5, 1). With k_min = 2 only
    grain 4 rattles. With k_min = 5 the first pass removes 0, 1, 2 and 4; then grain 3,
    left with only the frozen grain, goes too: the removal must iterate."""
    pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3], [3, 4], [3, 5]])
    net = dict(pairs=pairs, walls=np.array([[0, 0], [1, 0], [2, 0]]))
    frozen = np.array([False] * 5 + [True])
    two = A.coordination(net, frozen, k_min=2)
    np.testing.assert_array_equal(two["z"], [4, 4, 4, 5, 1, 0])
    np.testing.assert_array_equal(two["rattler"], [False, False, False, False, True, False])
    assert two["z_mean"] == pytest.approx(18 / 5) and two["rattler_fraction"] == pytest.approx(0.2)
    assert two["z_mean_no_rattlers"] == pytest.approx((4 + 4 + 4 + 4) / 4)
    np.testing.assert_array_equal(two["pz"], [0, 1, 0, 0, 3, 1])
    five = A.coordination(net, frozen, k_min=5)
    np.testing.assert_array_equal(five["rattler"], [True] * 5 + [False])
    assert np.isnan(five["z_mean_no_rattlers"]) and five["rattler_fraction"] == 1.0


@pytest.mark.parametrize("spring, plastic", [(1e-5, False), (1.0, True)])
def test_mobilisation_of_a_sphere_on_a_wall(spring, plastic):
    """A sphere pressed 1e-3 d into a wall with a stored tangential spring s: zeta =
    k_t s / (mu k_n overlap) below the cap; at the cap (s large) zeta = 1, plastic."""
    scene = jd.Scene(box=(4.0, 4.0, 4.0), boundary="free", walls=(jd.PlaneWall(),), tangential_damping=False)
    params = jd.make_params(scene, gamma_n=0.0, mu=0.5, gravity=(0.0, 0.0, 0.0))
    state = jd.init_state(scene, params, np.array([[2.0, 2.0, 0.5 - 1e-3]]), 0.5, overlap_tolerance=1e-2)
    state = state.replace(wall_history=jnp.asarray([[[spring, 0.0, 0.0]]], state.position.dtype))
    net = A.contact_network(scene, params, state)
    assert len(net["pairs"]) == 0 and net["walls"].tolist() == [[0, 0]]
    zeta, fraction = A.mobilisation(net["wall_ft"], net["wall_fn"], 0.5)
    k_t = float(params.tangential.k_t)
    want = 1.0 if plastic else k_t * spring / (0.5 * 2e5 * 1e-3)
    assert zeta[0] == pytest.approx(want, rel=1e-5) and fraction == float(plastic)
    co = A.coordination(net, np.zeros(1, bool), k_min=2)
    assert co["z"].tolist() == [1] and co["rattler"].tolist() == [True]


def test_force_distribution_is_a_density():
    f = np.random.default_rng(0).exponential(2.0, 10_000)
    centres, p = A.force_distribution(f, bins=50, f_max=10.0)
    width = centres[1] - centres[0]
    assert np.sum(p) * width == pytest.approx(np.mean(f / f.mean() < 10.0))
    np.testing.assert_allclose(p[:10], np.exp(-centres[:10]), rtol=0.1)  # exponential in f/<f>


@pytest.mark.parametrize("f_n, height, message", [
    ([], None, "empty"), ([0.0, 0.0], None, "every force is zero"), ([1.0, np.nan], None, "finite"),
    ([1.0, -0.5], None, ">= 0"), ([1.0, 0.0], [0.5, 4.5], "z = 4 d is zero")])
def test_force_distribution_refuses_what_has_no_distribution(f_n, height, message):
    with pytest.raises(ValueError, match=message):
        A.force_distribution(np.asarray(f_n), height=None if height is None else np.asarray(height), slab=2.0)


def test_force_distribution_per_slab_removes_the_depth_trend():
    """Forces exponential about a mean that grows with depth (heights at slab centres, 2 d
    slabs, mean 1 + z): per slab, P(f/<f>) is the exponential exp(-x); over the whole pile
    it is a mixture of exponentials, denser at small f (its density at 0 is <f> <1/mean>
    > 1 by Jensen)."""
    rng = np.random.default_rng(1)
    height = 2.0 * rng.integers(0, 10, 40_000) + 1.0
    f = (1.0 + height) * rng.exponential(1.0, height.shape)
    centres, local = A.force_distribution(f, bins=50, f_max=10.0, height=height, slab=2.0)
    np.testing.assert_allclose(local[:10], np.exp(-centres[:10]), rtol=0.1)
    _, pooled = A.force_distribution(f, bins=50, f_max=10.0)
    assert pooled[0] > 1.3 * local[0]
