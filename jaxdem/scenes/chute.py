"""Chute flow down an inclined plane (Silbert et al. 2001): base, fill, settling, tilt, ensembles.

A chute is a box periodic in x (flow) and y, free in z, over a base at z = 0:
- "rough": frozen grains cut from a random packing (a slab of thickness
  `ROUGH_BASE_THICKNESS` d of a frictionless packing poured on a flat floor), as Silbert;
- "ordered": a frozen triangular monolayer of touching grains;
- "smooth": a flat frictional wall (`PlaneWall`) at z = 0.
The pile is filled by placing grains at random on a loose lattice above the base and
settling them under gravity normal to the base; then gravity is tilted to
g = (sin theta, 0, -cos theta). Grain diameters are 1 (monodisperse) or uniform in
[1 - p, 1 + p] (mean 1, `polydispersity` p); mass = d^3 (unit density of a unit grain).
Everything is seeded and reproducible.

The pile height h (d) sets the number of flowing grains: N = h Lx Ly PHI_NOMINAL /
<pi d^3/6>, so that a settled pile at PHI_NOMINAL is h deep. Profiles take z from the
base surface (`Chute.z_base`: mean top of the base grains, 0 for the smooth wall).
"""
from __future__ import annotations

import dataclasses
import warnings
from typing import Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import validate as V
from ..engine.rollout import init_state, stack_states
from ..params import Params, make_params
from ..scene import PlaneWall, Scene
from ..state import State
from .packing import FILL_SPACING, SETTLE_KE, loose_lattice, settle

PHI_NOMINAL = 0.58           # packing fraction of a settled pile, sets N from h
ROUGH_BASE_THICKNESS = 1.2   # d, slab of the random packing kept as the rough base

Base = Literal["rough", "ordered", "smooth"]


@dataclasses.dataclass(frozen=True)
class ChuteConfig:
    """Geometry of a chute (lengths in d, angle in degrees). `seed` draws the fill (grain
    positions and diameters) and, unless `base_seed` is given, the rough base; a fixed
    `base_seed` gives piles of different seeds the same base surface (rough bases only:
    the ordered and smooth ones do not depend on a seed)."""

    theta: float = 24.0
    height: float = 20.0
    lx: float = 20.0
    ly: float = 10.0
    base: Base = "rough"
    polydispersity: float = 0.0
    seed: int = 0
    base_seed: Optional[int] = None

    def __post_init__(self):
        if not 0.0 <= self.theta < 90.0:
            raise ValueError(f"theta must be in [0, 90) degrees, got {self.theta}")
        if not self.height > 0:
            raise ValueError(f"height must be > 0 (in d), got {self.height}")
        if self.base not in ("rough", "ordered", "smooth"):
            raise ValueError(f"base must be 'rough', 'ordered' or 'smooth', got {self.base!r}")
        if not 0.0 <= self.polydispersity < 0.5:
            raise ValueError(f"polydispersity must be in [0, 0.5), got {self.polydispersity}")
        if self.base_seed is not None and not (isinstance(self.base_seed, (int, np.integer)) and self.base_seed >= 0):
            raise ValueError(f"base_seed must be None or an integer >= 0, got {self.base_seed!r}")
        for name in ("lx", "ly"):
            if not getattr(self, name) >= 3.5:
                raise ValueError(f"{name} must be >= 3.5 d (3 neighbour cutoffs), got {getattr(self, name)}")

    @property
    def max_diameter(self) -> float:
        return 1.0 + self.polydispersity


@dataclasses.dataclass(frozen=True)
class Chute:
    """A built chute: static scene, parameters (gravity tilted), settled state (step
    counter reset), the base surface height z_base (d) that profiles are measured from,
    the number of settling steps it took, whether it settled (translational kinetic
    energy per grain below SETTLE_KE when settling ended), and flow_time: tau of flow
    at this tilt behind the state (0 for a pile just built or tilted to another angle;
    the steady-flow criterion counts it)."""

    config: ChuteConfig
    scene: Scene
    params: Params
    state: State
    z_base: float
    settle_steps: int = 0
    settled: bool = True
    flow_time: float = 0.0


def gravity(theta_deg):
    """g = (sin theta, 0, -cos theta) for tilt angles theta (degrees), shape (..., 3)."""
    t = jnp.deg2rad(jnp.asarray(theta_deg))
    return jnp.stack([jnp.sin(t), jnp.zeros_like(t), -jnp.cos(t)], axis=-1)


def rough_base(lx, ly, seed=0, thickness=ROUGH_BASE_THICKNESS):
    """Frozen base grain centres (M, 3): a slab of a random packing poured on a floor.

    A frictionless, strongly damped packing of ~4 layers is settled on a flat wall; the
    M = 0.6 Lx Ly thickness / (pi/6) grains (a slab of `thickness` d at packing 0.6)
    whose centres are nearest the plane 1.5 d + thickness/2 above the floor (away from
    the wall's layering) are kept and shifted so their mean centre is at z = -0.5 (mean
    top surface at z = 0). M depends on the box alone, so bases of every seed stack
    into one ensemble.
    """
    rng = np.random.default_rng([seed, 1])
    n = int(4.0 * lx * ly * 0.6 / (np.pi / 6))
    scene = Scene(box=(lx, ly, 8.0), boundary="periodic_xy", friction=False, walls=(PlaneWall(),),
                  limit_damping=True)
    k_n, gamma_n = 2e4, 200.0  # soft and overdamped-ish: only the structure matters
    params = make_params(scene, k_n=k_n, gamma_n=gamma_n, dt=5e-4)
    x = loose_lattice(rng, lx, ly, 0.6, n, FILL_SPACING, 0.04)
    state = init_state(scene, params, x, 0.5)
    state, _, _ = settle(scene, params, state, max_steps=40_000, ke=1e-3)  # structure only
    z = np.asarray(state.position)
    m = int(0.6 * lx * ly * thickness / (np.pi / 6))
    base = z[np.argsort(np.abs(z[:, 2] - (1.5 + 0.5 * thickness)), kind="stable")[:m]]
    base[:, 2] -= base[:, 2].mean() + 0.5
    return base


def ordered_base(lx, ly):
    """Frozen triangular monolayer of touching unit grains (nearest spacing adjusted to
    fit the periodic box), centres at z = -0.5."""
    nx = max(int(round(lx)), 1)
    ny = max(2 * int(round(ly / np.sqrt(3.0))), 2)
    ax, ay = lx / nx, ly / ny
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    x = (i + 0.5 * (j % 2) + 0.25) * ax
    y = (j + 0.5) * ay
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, -0.5)], axis=1)


def _scene(config: ChuteConfig, friction, tangential_damping, normal, integrator, limit_damping, box_z,
           rolling=None, twisting=None, frozen_mass="infinite", compensated_positions=False):
    walls = (PlaneWall(),) if config.base == "smooth" else ()
    return Scene(box=(config.lx, config.ly, box_z), boundary="periodic_xy", normal=normal,
                 friction=friction, tangential_damping=tangential_damping, rotation=friction,
                 limit_damping=limit_damping, walls=walls, max_diameter=config.max_diameter,
                 integrator=integrator, monodisperse=config.polydispersity == 0,
                 frozen_grains=config.base != "smooth", rolling=rolling, twisting=twisting,
                 frozen_mass=frozen_mass, compensated_positions=compensated_positions)


def build(config: ChuteConfig = ChuteConfig(), *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5,
          dt=1e-4, friction=True, normal="hooke", integrator="extrapolated", limit_damping=False,
          settle_steps=100_000, force_dt=False, dtype=None, progress=False, rolling=None, twisting=None,
          resistance=None, frozen_mass="infinite", compensated_positions=False) -> Chute:
    """Builds a chute: base, random fill, settling under normal gravity, tilt.

    Material defaults are the Silbert reference grain (k_n = 2e5 mg/d, gamma_n = 50/tau,
    k_t = 2/7 k_n, gamma_t = 0, mu = 0.5, dt = 1e-4 tau). `friction=False` gives a
    frictionless scene (no history, no rotation; mu, k_t, gamma_t unused); gamma_t = 0
    (the default) one without the tangential dashpot (`Scene.tangential_damping`).
    Parameters and time step are checked before any work (`force_dt`: accept a time
    step `validate.check_time_step` refuses). `rolling`, `twisting`, `resistance`: the
    resistance sub-models and their parameters (`collision.collision_setup`). `settle_steps` bounds the
    settling run (it stops earlier once the translational kinetic energy per grain is
    below SETTLE_KE); a pile still moving then is built with a warning that says how far
    it is from settled, and `Chute.settled` False. `progress`: a bar for the settling.
    `frozen_mass`: how the base grains act in contacts (`Scene.frozen_mass`).
    `compensated_positions`: float32 positions with their rounding error carried
    (`Scene.compensated_positions`).
    """
    p = config.polydispersity
    mean_d3 = 1.0 + p * p if p > 0 else 1.0  # <d^3> for d uniform in [1-p, 1+p]
    n_flow = int(round(config.height * config.lx * config.ly * PHI_NOMINAL / (np.pi / 6 * mean_d3)))
    spacing = FILL_SPACING * config.max_diameter
    # z extent laying out the cell list (from the config alone, so every seed has the same scene)
    per_layer = int(config.lx // spacing) * int(config.ly // spacing)
    box_z = float(np.ceil(max(2.0 + spacing * (1 + -(-n_flow // per_layer)), 4.0 * (config.max_diameter + 0.2))))
    scene = _scene(config, friction, bool(np.any(np.asarray(gamma_t) != 0)), normal, integrator, limit_damping, box_z,
                   rolling, twisting, frozen_mass, compensated_positions)
    params = make_params(scene, k_n=k_n, gamma_n=gamma_n, k_t=k_t, gamma_t=gamma_t, mu=mu, dt=dt,
                         gravity=(0.0, 0.0, -1.0), dtype=dtype, **(resistance or {}))  # checks the material
    if settle_steps < 0:
        raise ValueError(f"settle_steps must be >= 0, got {settle_steps}")
    extremes = np.array([1.0 - p, 1.0 + p])  # the diameters' bounds: the check is conservative
    with warnings.catch_warnings():  # the refusals now, before the base is built; init_state warns
        warnings.simplefilter("ignore")
        V.check_time_step(scene, params, extremes ** 3, 0.5 * extremes, np.zeros(2, bool), force=force_dt)
    rng = np.random.default_rng([config.seed, 2])
    if config.base == "rough":
        base = rough_base(config.lx, config.ly, config.seed if config.base_seed is None else config.base_seed)
    elif config.base == "ordered":
        base = ordered_base(config.lx, config.ly)
    else:
        base = np.zeros((0, 3))
    z_base = 0.0
    z_fill = (base[:, 2].max() if len(base) else -0.5) + 0.5 + 0.6 * spacing
    fill = loose_lattice(rng, config.lx, config.ly, z_fill, n_flow, spacing,
                          0.5 * (spacing - config.max_diameter))
    diam = rng.uniform(1.0 - p, 1.0 + p, n_flow) if p > 0 else np.ones(n_flow)
    position = np.concatenate([base, fill])
    radius = np.concatenate([np.full(len(base), 0.5), 0.5 * diam])
    frozen = np.concatenate([np.ones(len(base), bool), np.zeros(n_flow, bool)])
    state = init_state(scene, params, position, radius, frozen=frozen, force_dt=force_dt, dtype=dtype)
    state, settled_in, energy = settle(scene, params, state, settle_steps, progress=progress)
    z = np.asarray(state.position)[:, 2]
    if np.any(z[~frozen] < (base[:, 2].min() if len(base) else 0.0)):
        raise RuntimeError("a grain fell through the base during filling; use a thicker rough base")
    settled = energy < SETTLE_KE
    if not settled:
        top = float(np.sort(z[~frozen])[-max(per_layer, 1):].mean()) + 0.5 - z_base  # top layer's upper surface
        moving = "(no settling step ran)" if not settled_in else (
            f"kinetic energy per grain {energy:.3g} mg d is {energy / SETTLE_KE:.3g} x the settled threshold "
            f"{SETTLE_KE:g}")
        warnings.warn(f"the pile did not settle in {settled_in} steps: {moving}, "
                      f"and its top is at {top:.3g} d for a nominal height of {config.height:g} d; "
                      "it is tilted as it is (raise settle_steps, CLI: --settle-steps)", stacklevel=2)
    return Chute(config, scene, params.replace(gravity=gravity(config.theta).astype(params.gravity.dtype)),
                 state.replace(step=jnp.zeros_like(state.step)), z_base, settled_in, settled)


def from_lammps_data(path, frozen_type: int, theta: float = 24.0, *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0,
                     mu=0.5, dt=1e-4, friction=True, normal="hooke", integrator="extrapolated", limit_damping=False,
                     force_dt=False, dtype=None, rolling=None, twisting=None, resistance=None,
                     frozen_mass="infinite", compensated_positions=False) -> Chute:
    """A chute from a LAMMPS `atom_style sphere` data file (`io.read_lammps_data`), tilted
    to theta (degrees): x and y periodic over the file's x, y bounds (shifted to start at
    0), z free; the atoms of type `frozen_type` are the frozen base; masses, velocities and
    spins as in the file (material as `build`). The base surface z_base is the mean top
    (z + R) of the frozen grains within one largest diameter of the highest; the config's
    height is the mobile grains' volume over Lx Ly PHI_NOMINAL; settled: translational
    kinetic energy per mobile grain below SETTLE_KE."""
    from ..io import read_lammps_data
    from .packing import translational_energy_per_grain
    data = read_lammps_data(path)
    frozen = data["type"] == int(frozen_type)
    types = sorted(set(data["type"].tolist()))
    if not frozen.any():
        raise ValueError(f"{path}: no atom of type {frozen_type} (--frozen-type): a chute needs a frozen base; "
                         f"the file's types are {types}")
    if frozen.all():
        raise ValueError(f"{path}: every atom is of the frozen type {frozen_type}: no grain to flow")
    box = data["box"]
    lx, ly = float(box[0, 1] - box[0, 0]), float(box[1, 1] - box[1, 0])
    position = data["position"] - np.array([box[0, 0], box[1, 0], 0.0])
    position[:, :2] = np.mod(position[:, :2], [lx, ly])
    radius, mass = data["radius"], data["mass"]
    p = float(max(2 * radius.max() - 1.0, 1.0 - 2 * radius.min(), 0.0))
    if p >= 0.5:
        raise ValueError(f"{path}: diameters {2 * radius.min():.3g}..{2 * radius.max():.3g} d: this chute takes "
                         "diameters within [0.5, 1.5) (d = 1, LAMMPS units lj)")
    top = position[frozen, 2] + radius[frozen]
    z_base = float(np.mean(top[top > top.max() - (1.0 + p)]))
    volume = float(np.sum(np.pi / 6.0 * (2 * radius[~frozen]) ** 3))
    config = ChuteConfig(theta=float(theta), height=volume / (lx * ly * PHI_NOMINAL), lx=lx, ly=ly, base="rough",
                         polydispersity=p)
    box_z = float(np.ceil(max(position[:, 2].max() + 2.0, 4.0 * (config.max_diameter + 0.2))))
    scene = _scene(config, friction, bool(np.any(np.asarray(gamma_t) != 0)), normal, integrator, limit_damping, box_z,
                   rolling, twisting, frozen_mass, compensated_positions)
    if p == 0 and np.ptp(mass[~frozen]) > 0:
        scene = scene.replace(monodisperse=False)  # equal sizes, unequal densities
    params = make_params(scene, k_n=k_n, gamma_n=gamma_n, k_t=k_t, gamma_t=gamma_t, mu=mu, dt=dt,
                         gravity=tuple(float(g) for g in np.asarray(gravity(theta))), dtype=dtype,
                         **(resistance or {}))
    state = init_state(scene, params, position, radius, mass=mass, velocity=data["velocity"],
                       angular_velocity=data["angular_velocity"] if scene.rotation else None, frozen=frozen,
                       force_dt=force_dt, dtype=dtype)
    settled = translational_energy_per_grain(state) < SETTLE_KE
    return Chute(config, scene, params, state, z_base, 0, bool(settled))


def tilt(chute: Chute, theta) -> Chute:
    """The same chute at another tilt angle (degrees); its flow time restarts at 0
    unless the angle is unchanged."""
    config = dataclasses.replace(chute.config, theta=float(theta))
    return dataclasses.replace(chute, config=config, flow_time=chute.flow_time if config == chute.config else 0.0,
                               params=chute.params.replace(gravity=gravity(theta).astype(chute.params.gravity.dtype)))


def ensemble_members(chutes, thetas=None):
    """The members of an ensemble, seed-major: each chute tilted to every theta."""
    return [tilt(c, t) for c in chutes for t in (thetas if thetas is not None else [c.config.theta])]


def ensemble(chutes, thetas=None):
    """Stacks chutes (same scene; e.g. different seeds) into one batch, optionally each at
    every tilt angle in `thetas` (members ordered seed-major). Returns (scene, params,
    state, list of (seed, theta) per member)."""
    chutes = ensemble_members(chutes, thetas)
    scene = chutes[0].scene
    if any(c.scene != scene for c in chutes):
        raise ValueError("chutes of one ensemble must share a scene (box, base, material switches)")
    state = stack_states(scene, [c.state for c in chutes])
    params = jax.tree.map(lambda *a: jnp.stack(a), *[c.params for c in chutes])
    return scene, params, state, [(c.config.seed, c.config.theta) for c in chutes]
