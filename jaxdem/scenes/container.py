"""Packings poured into a container and settled under gravity (Silbert et al. 2002).

Containers: "box", a periodic box in x and y over a flat floor at z = 0; "cylinder", a
vertical cylinder of diameter D (`walls.CylinderWall`) over the same floor. The grains
start all at once on a loose jittered lattice filling the container from the floor up
(packing fraction ~0.45, no overlaps) and settle under g = (0, 0, -1) until the
translational kinetic energy per grain is below `SETTLE_KE` (rotation is reported, not
judged: an isolated grain spinning about the vertical never stops without twisting
resistance). Grain diameters are 1, or uniform in [1 - p, 1 + p]; mass = d^3.

`measure` reports the packing (`analysis.packing` definitions): bulk packing fraction,
coordination with and without rattlers, P(z), plastic contacts, kinetic energies.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp
import numpy as np

from .. import analysis as A
from .. import validate as V
from ..engine.rollout import init_state
from ..params import Params, make_params
from ..scene import Scene
from ..state import State
from ..walls import CylinderWall, PlaneWall
from .packing import FILL_SPACING, SETTLE_KE, settle

Container = Literal["box", "cylinder"]
CONTAINERS = ("box", "cylinder")
BULK_MARGIN = 2.0  # d: the bulk slab starts this far above the floor and ends this far below the top
TOP_QUANTILE = 0.98  # the pile's top: this quantile of the grain centres' heights


@dataclasses.dataclass(frozen=True)
class PackConfig:
    """What is poured where: n grains, container "box" (lx x ly, periodic) or
    "cylinder" (inner diameter), polydispersity p, seed."""

    container: Container = "box"
    n: int = 2000
    lx: float = 10.0
    ly: float = 10.0
    diameter: float = 10.0
    polydispersity: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if self.container not in CONTAINERS:
            raise ValueError(f"container must be one of {CONTAINERS}, got {self.container!r}")
        if int(self.n) != self.n or self.n < 1:
            raise ValueError(f"n must be a whole number >= 1, got {self.n}")
        for name in ("lx", "ly"):
            if not getattr(self, name) >= 3.5:
                raise ValueError(f"{name} must be >= 3.5 d (3 neighbour cutoffs), got {getattr(self, name)}")
        if not self.diameter >= 3.0:
            raise ValueError(f"diameter must be >= 3 d, got {self.diameter}")
        if not 0.0 <= self.polydispersity < 0.5:
            raise ValueError(f"polydispersity must be in [0, 0.5), got {self.polydispersity}")

    @property
    def area(self) -> float:
        """Footprint (d^2)."""
        return self.lx * self.ly if self.container == "box" else np.pi * self.diameter ** 2 / 4.0


@dataclasses.dataclass(frozen=True)
class Pack:
    """A settled (or not) packing: config, scene, params, state, the settling steps run,
    whether it settled, and why not."""

    config: PackConfig
    scene: Scene
    params: Params
    state: State
    steps: int
    settled: bool
    reason: str


def _sites(config: PackConfig, rng, spacing):
    """n jittered sites of a loose simple-cubic lattice inside the container, layer by
    layer from the floor, in random order within each layer; and the fill's top (d)."""
    d_max = 1.0 + config.polydispersity
    if config.container == "box":
        nx, ny = int(config.lx // spacing), int(config.ly // spacing)
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        layer = np.stack([(i.ravel() + 0.5) * config.lx / nx, (j.ravel() + 0.5) * config.ly / ny], 1)
    else:
        r, c = 0.5 * config.diameter, 0.5 * config.diameter + 1.0
        k = np.arange(-int(r // spacing) - 1, int(r // spacing) + 2) * spacing
        i, j = np.meshgrid(k, k, indexing="ij")
        keep = np.hypot(i, j) <= r - 0.5 * d_max - 0.5 * (spacing - d_max) - 1e-9
        layer = np.stack([i[keep] + c, j[keep] + c], 1)
    if len(layer) == 0:
        raise ValueError("the container is narrower than one lattice spacing")
    n_layers = -(-config.n // len(layer))
    z = 0.5 * d_max + 0.05 + spacing * np.arange(n_layers)
    sites = np.concatenate([np.column_stack([layer, np.full(len(layer), zk)]) for zk in z])
    sites = sites[np.lexsort((rng.random(len(sites)), sites[:, 2]))][:config.n]
    jitter = 0.5 * (spacing - d_max)
    return sites + rng.uniform(-jitter, jitter, sites.shape) * np.array([1.0, 1.0, 0.0]), z[-1] + 0.5 * d_max


def _scene(config, box_z, normal, friction, tangential_damping, integrator, limit_damping, rolling, twisting):
    d_max = 1.0 + config.polydispersity
    common = dict(normal=normal, friction=friction, tangential_damping=tangential_damping, rotation=friction,
                  limit_damping=limit_damping, max_diameter=d_max, integrator=integrator,
                  monodisperse=config.polydispersity == 0, frozen_grains=False, rolling=rolling, twisting=twisting)
    if config.container == "box":
        return Scene(box=(config.lx, config.ly, box_z), boundary="periodic_xy", walls=(PlaneWall(),), **common), [0.0]
    c = 0.5 * config.diameter + 1.0
    return (Scene(box=(2 * c, 2 * c, box_z), boundary="free", walls=(PlaneWall(), CylinderWall((c, c))), **common),
            [0.0, 0.5 * config.diameter])


def build(config: PackConfig = PackConfig(), *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5, dt=1e-4,
          friction=True, normal="hooke", integrator="extrapolated", limit_damping=False, max_steps=200_000,
          ke=SETTLE_KE, force_dt=False, dtype=None, progress=False, rolling=None, twisting=None,
          resistance=None) -> Pack:
    """Fills the container and settles it (material as `chute.build`; parameters and the
    time step checked before any work). Settling stops once the translational kinetic
    energy per grain is below `ke` (mg d, checked every 2000 steps) or after max_steps."""
    if int(max_steps) != max_steps or max_steps < 0:
        raise ValueError(f"max_steps must be a whole number >= 0, got {max_steps}")
    p = config.polydispersity
    spacing = FILL_SPACING * (1.0 + p)
    rng = np.random.default_rng([config.seed, 3])
    position, top = _sites(config, rng, spacing)
    scene, offsets = _scene(config, float(np.ceil(top + 2.0)), normal, friction,
                            bool(np.any(np.asarray(gamma_t) != 0)), integrator, limit_damping, rolling, twisting)
    params = make_params(scene, k_n=k_n, gamma_n=gamma_n, k_t=k_t, gamma_t=gamma_t, mu=mu, dt=dt,
                         gravity=(0.0, 0.0, -1.0), wall_offset=offsets, dtype=dtype, **(resistance or {}))
    extremes = np.array([1.0 - p, 1.0 + p])
    V.check_time_step(scene, params, extremes ** 3, 0.5 * extremes, np.zeros(2, bool), force=force_dt)
    diam = rng.uniform(1.0 - p, 1.0 + p, config.n) if p > 0 else np.ones(config.n)
    state = init_state(scene, params, position, 0.5 * diam, mass=diam ** 3, force_dt=force_dt, dtype=dtype)
    state, steps, energy = settle(scene, params, state, int(max_steps), ke=ke, progress=progress)
    escaped = _escaped(config, scene, params, state)
    if escaped:
        raise RuntimeError(f"{escaped} grains left the {config.container} while settling: the time step is too "
                           "large for the contacts (overlaps blew up)")
    settled = energy < ke
    reason = (f"translational kinetic energy per grain {energy:.3g} mg d < {ke:g} after {steps} steps"
              if settled else
              "no settling step ran (max_steps = 0)" if not steps else
              f"translational kinetic energy per grain {energy:.3g} mg d is still {energy / ke:.3g} x the "
              f"threshold {ke:g} after {steps} steps (raise max_steps)")
    return Pack(config, scene, params, state.replace(step=jnp.zeros_like(state.step)), steps, bool(settled), reason)


def _escaped(config, scene, params, state) -> int:
    """Grains outside the closed container (below the floor, outside the cylinder)."""
    x = np.asarray(state.position)
    out = x[:, 2] < 0.0
    if config.container == "cylinder":
        c = np.asarray(scene.walls[1].center)
        out |= np.hypot(x[:, 0] - c[0], x[:, 1] - c[1]) > float(params.wall_offset[1])
    return int(out.sum())


def measure(pack: Pack) -> dict:
    """The packing's numbers (JSON-ready): n, phi (bulk slab BULK_MARGIN above the floor
    to BULK_MARGIN below the top, the TOP_QUANTILE of centre heights, over the whole
    footprint; NaN if the pile is thinner), z_mean, z_mean_no_rattlers, rattler_fraction
    and k_min (4 frictionless, 2 frictional), pz, plastic_fraction (NaN frictionless),
    isostatic_z, ke_per_grain {translational, rotational} (mg d), settled and
    settled_reason, time_tau (settling time), z_top."""
    scene, params, state = pack.scene, pack.params, pack.state
    net = A.contact_network(scene, params, state)
    frictional = scene.friction
    co = A.coordination(net, np.asarray(state.frozen), k_min=2 if frictional else 4)
    plastic = float("nan")
    if frictional:
        f_n = np.concatenate([net["pair_fn"], net["wall_fn"]])
        f_t = np.concatenate([net["pair_ft"], net["wall_ft"]])
        _, plastic = A.mobilisation(f_t, f_n, float(params.tangential.mu))
    z = np.asarray(state.position)[:, 2]
    z_top = float(np.quantile(z, TOP_QUANTILE))
    lo, hi = BULK_MARGIN, z_top - BULK_MARGIN
    phi = A.slab_packing_fraction(state.position, state.radius, lo, hi, pack.config.area) if hi > lo else float("nan")
    trans, rot = (float(e) / pack.config.n for e in A.kinetic_energy(state))
    return dict(n=pack.config.n, container=pack.config.container, phi=phi, z_mean=co["z_mean"],
                z_mean_no_rattlers=co["z_mean_no_rattlers"], rattler_fraction=co["rattler_fraction"],
                k_min=co["k_min"], pz=co["pz"].tolist(), plastic_fraction=plastic,
                isostatic_z=A.ISOSTATIC_Z[bool(frictional)],
                ke_per_grain=dict(translational=trans, rotational=rot),
                settled=pack.settled, settled_reason=pack.reason, time_tau=pack.steps * float(params.dt),
                z_top=z_top)

