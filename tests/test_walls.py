"""Cylinder and cone walls (`jaxdem.walls`): with the Hooke law a grain hitting either
along the surface's normal moves exactly as on the tangent plane; the Hertz law (LAMMPS's
form) sees the wall as a partner of radius -2 r (LAMMPS's convention, r the surface's
distance from the axis at the contact point), the cone's rim as flat; the cone's rim
pushes along the line to the rim; gradients with respect to the radius (cylinder) and
the rim radius (cone) match central differences and are finite at zero overlap, with
either law; run files keep the shapes."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import io

jax.config.update("jax_enable_x64", True)
CENTER = np.array([5.0, 5.0])
R = 3.0
PHI = 0.7  # azimuth of the impact (rad): not along an axis
V_N = 1.0
N_STEPS = 400  # the contact (t_c = 7e-3 tau) and free flight on both sides at dt = 5e-5


def impact(wall, offset, start, direction, k_n=2e5, **kw):
    """A sphere (d = 1) moving at V_N along `direction` from `start`; final (position, velocity)."""
    scene = jd.Scene(box=(12.0, 12.0, 12.0), boundary="free", walls=(wall,), tangential_damping=False, **kw)
    params = jd.make_params(scene, k_n=k_n, dt=5e-5, gravity=(0.0, 0.0, 0.0), wall_offset=[offset],
                            dtype=jnp.float64)
    state = jd.init_state(scene, params, np.asarray([start]), 0.5, velocity=np.asarray([V_N * direction]),
                          dtype=jnp.float64)
    final, _ = jd.rollout(scene, params, state, N_STEPS)
    return scene, params, state, final


def test_radial_impact_on_a_cylinder_is_the_tangent_plane_impact():
    e = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    start = np.array([*CENTER, 6.0]) + (R - 0.5 - 0.01) * e  # 0.01 d from the wall
    _, _, _, cyl = impact(jd.CylinderWall(tuple(CENTER)), R, start, e)
    contact = np.array([*CENTER, 0.0]) + R * e
    _, _, _, plane = impact(jd.PlaneWall(tuple(-e)), float(-e @ contact), start, e)
    np.testing.assert_allclose(np.asarray(cyl.velocity), np.asarray(plane.velocity), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cyl.position), np.asarray(plane.position), rtol=0, atol=1e-12)
    e_n = -float(cyl.velocity[0] @ e) / V_N
    gamma, k = 50.0, 2e5
    assert e_n == pytest.approx(math.exp(-gamma / 2 * math.pi / math.sqrt(k - gamma ** 2 / 4)), abs=2e-3)


def test_normal_impact_on_a_cone_is_the_tangent_plane_impact():
    cone = jd.ConeWall(tuple(CENTER), z0=2.0, half_angle=30.0)
    a = math.radians(30.0)
    e_r = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    m = -math.cos(a) * e_r + math.sin(a) * np.array([0.0, 0.0, 1.0])  # inward normal of the funnel
    point = np.array([*CENTER, 2.0]) + (1.0 + 1.5 * math.tan(a)) * e_r + np.array([0.0, 0.0, 1.5])
    start = point + (0.5 + 0.01) * m
    _, _, _, on_cone = impact(cone, 1.0, start, -m)
    _, _, _, on_plane = impact(jd.PlaneWall(tuple(m)), float(m @ point), start, -m)
    np.testing.assert_allclose(np.asarray(on_cone.velocity), np.asarray(on_plane.velocity), rtol=0, atol=1e-12)
    assert float(on_cone.velocity[0] @ m) > 0.8 * V_N  # it rebounded


def test_cone_rim_pushes_along_the_line_to_the_rim():
    """Below the orifice's rim (radius 1 at z0 = 2) the nearest wall point is the rim:
    a grain 0.495 d from it feels k_n 0.005 along the line from the rim."""
    cone = jd.ConeWall(tuple(CENTER), z0=2.0, half_angle=30.0)
    u = 0.99 * np.array([0.3, -0.4])  # (rho - R0, z - z0) / its length 0.5
    e_r = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    x = np.array([*CENTER, 2.0]) + (1.0 + u[0]) * e_r + np.array([0.0, 0.0, u[1]])
    scene = jd.Scene(box=(12.0, 12.0, 12.0), boundary="free", walls=(cone,), friction=False)
    params = jd.make_params(scene, gamma_n=0.0, gravity=(0.0, 0.0, 0.0), wall_offset=[1.0], dtype=jnp.float64)
    state = jd.init_state(scene, params, x[None], 0.5, dtype=jnp.float64, overlap_tolerance=0.1)
    direction = (u[0] * e_r + np.array([0.0, 0.0, u[1]])) / np.linalg.norm(u)
    np.testing.assert_allclose(np.asarray(state.force[0]), 2e5 * 0.005 * direction, rtol=1e-9)


def hertz_force(wall, offset, x):
    """Force on a frictionless, undamped unit sphere at x against `wall` (Hertz as LAMMPS)."""
    scene = jd.Scene(box=(12.0, 12.0, 12.0), boundary="free", walls=(wall,), friction=False, normal="hertz_lammps")
    params = jd.make_params(scene, k_n=2e5, gamma_n=0.0, gravity=(0.0, 0.0, 0.0), wall_offset=[offset],
                            dtype=jnp.float64)
    return np.asarray(jd.init_state(scene, params, x[None], 0.5, dtype=jnp.float64, overlap_tolerance=0.1).force[0])


def test_hertz_sees_curved_walls_as_partners_of_radius_minus_two_r():
    """F = k_n delta sqrt(delta R_eff) along the normal, R_eff = R_i R_w/(R_i + R_w) with
    R_w = -2 r: on the cylinder r = its radius (R_eff = 0.5 x 6 / 5.5, 4.4% stiffer than
    a plane), on the cone's funnel the radius of the contact point, at the rim R_eff = R_i."""
    k, delta, r_i = 2e5, 0.004, 0.5
    law = lambda r_eff: k * delta * math.sqrt(delta * r_eff)
    partner = lambda r: r_i * (-2.0 * r) / (r_i - 2.0 * r)
    e = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    f = hertz_force(jd.CylinderWall(tuple(CENTER)), R, np.array([*CENTER, 6.0]) + (R - r_i + delta) * e)
    np.testing.assert_allclose(f, -law(partner(R)) * e, rtol=1e-12)
    assert law(partner(R)) / law(r_i) > 1.04  # a flat contact would fail the line above
    cone, a = jd.ConeWall(tuple(CENTER), z0=2.0, half_angle=30.0), math.radians(30.0)
    m = -math.cos(a) * e + math.sin(a) * np.array([0.0, 0.0, 1.0])
    point = np.array([*CENTER, 2.0]) + (1.0 + 1.5 * math.tan(a)) * e + np.array([0.0, 0.0, 1.5])
    f = hertz_force(cone, 1.0, point + (r_i - delta) * m)
    np.testing.assert_allclose(f, law(partner(1.0 + 1.5 * math.tan(a))) * m, rtol=1e-12)
    u = (r_i - delta) * np.array([0.6, -0.8])  # below the rim (radius 1 at z0 = 2): a flat contact
    x = np.array([*CENTER, 2.0]) + (1.0 + u[0]) * e + np.array([0.0, 0.0, u[1]])
    np.testing.assert_allclose(f := hertz_force(cone, 1.0, x), law(r_i) * (u[0] * e + [0, 0, u[1]]) / (r_i - delta),
                               rtol=1e-12)
    assert np.all(np.isfinite(f))


@pytest.mark.parametrize("gap", [0.01, 0.0])
def test_hertz_cylinder_radius_gradient_matches_central_differences(gap):
    """As the Hooke check below, with the Hertz law, whose stiffness now depends on the
    radius through R_eff too (k_n = 2e6: the contact ends within the run)."""
    e = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    start = np.array([*CENTER, 6.0]) + (R - 0.5 - gap) * e
    scene, params, state, final = impact(jd.CylinderWall(tuple(CENTER)), R, start, e, k_n=2e6,
                                         normal="hertz_lammps", contact_edges="window")

    def radial(radius):
        p = params.replace(wall_offset=jnp.asarray([radius]))
        return jd.rollout(scene, p, state, N_STEPS)[0].position[0, :2] @ e[:2]

    assert float(final.velocity[0] @ e) < 0  # rebounded
    g = float(jax.grad(radial)(jnp.float64(R)))
    h = 1e-6
    fd = (float(radial(R + h)) - float(radial(R - h))) / (2 * h)
    assert np.isfinite(g) and abs(fd) > 0.1
    assert g == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("gap", [0.01, 0.0])
def test_cylinder_radius_gradient_matches_central_differences(gap):
    """d(final radial position)/dR by reverse mode = central differences (the grain
    rebounds later from a wider silo: about 1 + e_n); finite when the grain starts
    touching (gap 0). With contact_edges="window", the mode for gradients: with sampled
    edges the final position carries the restitution's sawtooth in the contact's entry
    phase, whose slope central differences see and the derivative does not (README,
    "Known limitations")."""
    e = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    start = np.array([*CENTER, 6.0]) + (R - 0.5 - gap) * e
    scene, params, state, _ = impact(jd.CylinderWall(tuple(CENTER)), R, start, e, contact_edges="window")

    def radial(radius):
        p = params.replace(wall_offset=jnp.asarray([radius]))
        return jd.rollout(scene, p, state, N_STEPS)[0].position[0, :2] @ e[:2]

    g = float(jax.grad(radial)(jnp.float64(R)))
    h = 1e-6
    fd = (float(radial(R + h)) - float(radial(R - h))) / (2 * h)
    assert np.isfinite(g) and abs(fd) > 0.1
    assert g == pytest.approx(fd, rel=1e-6)


@pytest.mark.parametrize("gap", [0.01, 0.0])
def test_cone_radius_gradient_matches_central_differences(gap):
    """d(final position along the funnel's normal)/dR0 by reverse mode = central
    differences, for the normal impact on the cone's funnel (a wider cone moves the
    surface out by cos(a) per unit of R0: the grain rebounds later); finite when the grain
    starts touching (gap 0). contact_edges="window", as for the cylinder."""
    cone = jd.ConeWall(tuple(CENTER), z0=2.0, half_angle=30.0)
    a = math.radians(30.0)
    e_r = np.array([math.cos(PHI), math.sin(PHI), 0.0])
    m = -math.cos(a) * e_r + math.sin(a) * np.array([0.0, 0.0, 1.0])
    point = np.array([*CENTER, 2.0]) + (1.0 + 1.5 * math.tan(a)) * e_r + np.array([0.0, 0.0, 1.5])
    scene, params, state, _ = impact(cone, 1.0, point + (0.5 + gap) * m, -m, contact_edges="window")

    def along_normal(radius):
        p = params.replace(wall_offset=jnp.asarray([radius]))
        return jd.rollout(scene, p, state, N_STEPS)[0].position[0] @ m

    g = float(jax.grad(along_normal)(jnp.float64(1.0)))
    h = 1e-6
    fd = (float(along_normal(1.0 + h)) - float(along_normal(1.0 - h))) / (2 * h)
    assert np.isfinite(g) and abs(fd) > 0.1
    assert g == pytest.approx(fd, rel=1e-6)


def test_wall_shapes_round_trip_and_bad_radius():
    scene = jd.Scene(box=(12.0, 12.0, 12.0), boundary="free",
                     walls=(jd.PlaneWall((0.0, 0.3, 1.0)), jd.CylinderWall((5.0, 5.0)),
                            jd.ConeWall((5.0, 5.0), z0=1.0, half_angle=35.0)))
    back = io.scene_from_json(io.scene_to_json(scene))
    assert back == scene and hash(back) == hash(scene)
    with pytest.raises(ValueError, match=r"wall_offset\[1\] \(the cylinder wall's radius\) must be > 0"):
        jd.make_params(scene, wall_offset=[0.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="wall_offset is required with cylinder and cone walls"):
        jd.make_params(scene)
    with pytest.raises(ValueError, match="half_angle must be in"):
        jd.ConeWall(half_angle=90.0)
