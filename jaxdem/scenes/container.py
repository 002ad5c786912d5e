"""Packings poured into a container and settled under gravity (Silbert et al. 2002).

Containers: "box", a periodic box in x and y (or one closed by flat side walls) over a
flat floor at z = 0; "cylinder", a
vertical cylinder of diameter D (`walls.CylinderWall`) over the same floor; "hopper",
that cylinder above a cone (`walls.ConeWall`, half-angle a from the vertical) narrowing
to a circular orifice of diameter d_o at z = 0, closed by the floor (the shutter that
`scenes.discharge` opens). The cone meets the cylinder at z_1 = (D - d_o)/(2 tan a).
The grains start all at once on a loose jittered lattice filling the container from the floor up
(packing fraction ~0.45, no overlaps) and settle under g = (0, 0, -1) until the
translational kinetic energy per grain is below SETTLE_FRACTION = 0.4 of the elastic
energy of a contact carrying one grain's weight (`packing.weight_energy`, Hooke
(m g)^2 / (2 k_n): 1e-6 mg d at k_n = 2e5), so that the pile's vibration is below the top
grains' static overlap and does not open their contacts. Positions need float64 for
stiff grains: float32 is refused where the weight's overlap spans under MIN_RESOLVED
round-off steps. Rotation is reported, not judged (an isolated grain spinning
about the vertical never stops without twisting resistance). Grain diameters are 1, or
uniform in [1 - p, 1 + p]; mass = d^3.

`measure` reports the packing (`analysis.packing` definitions): bulk packing fraction,
coordination with and without rattlers, P(z), plastic contacts, kinetic energies.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Literal, Optional

import jax.numpy as jnp
import numpy as np

from .. import analysis as A
from .. import validate as V
from ..engine.rollout import init_state, run
from ..params import Params, make_params
from ..scene import Scene
from ..state import State
from ..walls import ConeWall, CylinderWall, PlaneWall
from . import insertion as I
from .packing import FILL_SPACING, MIN_RESOLVED, SETTLE_FRACTION, settle, weight_energy, weight_overlap

Container = Literal["box", "cylinder", "hopper"]
CONTAINERS = ("box", "cylinder", "hopper")
BULK_MARGIN = 2.0  # d: the bulk slab starts this far above the floor and ends this far below the top
TOP_QUANTILE = 0.98  # the pile's top: this quantile of the grain centres' heights
POUR_LAYER = 3.0  # d: height of the pour's insertion region, 1 d above the all-at-once fill's top
POUR_INTERVAL = 0.1  # tau between insertions
MAX_POUR_FRACTION = 0.3  # random sequential insertion fills space up to ~0.38; beyond 0.3 it slows down
LINING = 1.0  # d: diameter of the frozen grains lining rough walls, and their spacing


def lining(config, top):
    """Centres (M, 3) of the frozen unit grains lining a rough container's round walls up
    to height `top`, each touching its wall: rings LINING apart (in angle at least LINING
    apart, every other ring turned by half a step) on the cylinder at radius D/2 - 1/2,
    and for a hopper also on the cone, LINING apart along its slant from the rim up
    (centre 1/2 inside the funnel: rho = d_o/2 + s sin a - cos a / 2, z = s cos a +
    sin a / 2), the cylinder's rings starting LINING clear of the cone's last. The
    lowest cone ring sits on the rim, so the free orifice is d_o - 1 - cos a wide."""
    c = 0.5 * config.diameter + 1.0
    rings = []  # (rho, z)
    z_start = 0.5
    if config.container == "hopper":
        a = np.radians(config.half_angle)
        s = 0.0
        while True:
            rho, z = 0.5 * config.orifice + s * np.sin(a) - 0.5 * np.cos(a), s * np.cos(a) + 0.5 * np.sin(a)
            if rho > 0.5 * config.diameter - 0.5 or z > top:
                break
            rings.append((rho, z))
            s += LINING
        if rings:
            rho, z = rings[-1]
            gap = 0.5 * config.diameter - 0.5 - rho
            z_start = z + np.sqrt(max(0.0, LINING ** 2 - gap ** 2))
    rings += [(0.5 * config.diameter - 0.5, z) for z in np.arange(z_start, top + 1e-9, LINING)]
    out = []
    for k, (rho, z) in enumerate(rings):
        m = int(np.floor(2 * np.pi * rho / LINING)) if rho >= 0.5 * LINING else 1
        phi = 2 * np.pi * (np.arange(m) + 0.5 * (k % 2)) / m
        out.append(np.column_stack([c + rho * np.cos(phi), c + rho * np.sin(phi), np.full(m, z)]))
    return np.concatenate(out) if out else np.zeros((0, 3))


@dataclasses.dataclass(frozen=True)
class PackConfig:
    """What is poured where: n grains, container "box" (lx x ly, periodic), "cylinder"
    (inner diameter) or "hopper" (diameter, orifice diameter, cone half_angle in degrees
    from the vertical), polydispersity p, seed; all at once, or poured at pour_rate
    grains per tau, or in batches filling the insertion region to pour_fraction (LAMMPS
    `fix pour ... vol`), with velocities uniform in pour_velocity = (vx_lo, vx_hi,
    vy_lo, vy_hi, vz) (d/tau; LAMMPS `vel`); round walls flat, or
    rough: lined with frozen unit grains (`lining`); a box periodic in x and y, or closed
    by flat side walls (side_walls: planes at x = 0, lx and y = 0, ly)."""

    container: Container = "box"
    n: int = 2000
    lx: float = 10.0
    ly: float = 10.0
    diameter: float = 10.0
    orifice: float = 4.0
    half_angle: float = 30.0
    polydispersity: float = 0.0
    seed: int = 0
    pour_rate: Optional[float] = None
    pour_fraction: Optional[float] = None
    pour_velocity: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    rough: bool = False
    side_walls: bool = False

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
        if self.pour_rate is not None and not (math.isfinite(self.pour_rate) and self.pour_rate > 0):
            raise ValueError(f"pour_rate must be > 0 grains per tau (or None: all at once), got {self.pour_rate}")
        if self.pour_fraction is not None:
            if self.pour_rate is not None:
                raise ValueError("give pour_rate or pour_fraction, not both")
            if not 0.0 < self.pour_fraction <= MAX_POUR_FRACTION:
                raise ValueError(f"pour_fraction must be in (0, {MAX_POUR_FRACTION:g}], got {self.pour_fraction}")
        v = tuple(float(c) for c in self.pour_velocity)
        if len(v) != 5 or not all(map(math.isfinite, v)) or v[0] > v[1] or v[2] > v[3]:
            raise ValueError("pour_velocity must be 5 finite numbers vx_lo <= vx_hi, vy_lo <= vy_hi, vz, got "
                             f"{self.pour_velocity}")
        object.__setattr__(self, "pour_velocity", v)
        if self.rough and self.container == "box":
            raise ValueError("rough walls line a cylinder or hopper (the box has no round wall)")
        if self.side_walls and self.container != "box":
            raise ValueError(f"side_walls close a box, not a {self.container}")
        if self.container == "hopper":
            if not 1.0 <= self.orifice < self.diameter:
                raise ValueError(f"orifice must be in [1, diameter = {self.diameter:g}) d, got {self.orifice}")
            if not 10.0 <= self.half_angle <= 80.0:
                raise ValueError(f"half_angle must be in [10, 80] degrees, got {self.half_angle}")

    @property
    def area(self) -> float:
        """Footprint of the part with vertical walls (d^2)."""
        return self.lx * self.ly if self.container == "box" else np.pi * self.diameter ** 2 / 4.0

    @property
    def free_orifice(self) -> float:
        """Width (d) of a hopper's opening between the walls, or between the lowest ring
        of a rough hopper's lining (`lining`): d_o - 1 - cos a."""
        return self.orifice - (LINING * (1.0 + np.cos(np.radians(self.half_angle))) if self.rough else 0.0)

    @property
    def cone_top(self) -> float:
        """z_1 (d): where a hopper's cone meets its cylinder; 0 for the other containers."""
        if self.container != "hopper":
            return 0.0
        return 0.5 * (self.diameter - self.orifice) / np.tan(np.radians(self.half_angle))

    def section_point(self, rng, radius, z):
        """A random (x, y) for a grain of `radius` at height z, uniform over the
        container's cross-section, `insertion.CLEARANCE` clear of the round walls (or
        their lining) and of side walls; in a periodic box clear of the edges, so that
        grains placed this way never overlap across them."""
        if self.container == "box":
            gap = radius + (I.CLEARANCE if self.side_walls else 0.0)
            return gap + rng.random(2) * (np.array([self.lx, self.ly]) - 2 * gap)
        c = 0.5 * self.diameter + 1.0
        rho = self.inner_radius(z, radius + I.CLEARANCE) * np.sqrt(rng.random())
        phi = 2 * np.pi * rng.random()
        return np.array([c + rho * np.cos(phi), c + rho * np.sin(phi)])

    def inner_radius(self, z, clearance, lined=True):
        """Radius (d) within which a grain centre at height z stays `clearance` from the
        round walls (cylinder, cone), or from their lining (rough walls, `lined`: one
        diameter further in); None for the box."""
        if self.container == "box":
            return None
        clearance = clearance + (LINING if self.rough and lined else 0.0)
        r = 0.5 * self.diameter - clearance
        if self.container == "hopper":
            a = np.radians(self.half_angle)
            r = min(r, 0.5 * self.orifice + z * np.tan(a) - clearance / np.cos(a))
        return r


@dataclasses.dataclass(frozen=True)
class Pack:
    """A settled (or not) packing: config, scene, params, state, the settling steps run,
    whether it settled, and why not; `threshold` the translational kinetic energy per grain
    (mg d) it was judged settled below."""

    config: PackConfig
    scene: Scene
    params: Params
    state: State
    steps: int
    settled: bool
    reason: str
    threshold: float


def _sites(config: PackConfig, rng, spacing):
    """n jittered sites of a loose simple-cubic lattice inside the container, layer by
    layer from the floor, in random order within each layer; and the fill's top (d)."""
    d_max = 1.0 + config.polydispersity
    clearance = 0.5 * d_max + 0.5 * (spacing - d_max) + 1e-9  # jittered sites keep clear of the round walls
    if config.container == "box":
        nx, ny = int(config.lx // spacing), int(config.ly // spacing)
        i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        grid = np.stack([(i.ravel() + 0.5) * config.lx / nx, (j.ravel() + 0.5) * config.ly / ny], 1)
    else:
        c = 0.5 * config.diameter + 1.0
        k = np.arange(-int(0.5 * config.diameter // spacing) - 1, int(0.5 * config.diameter // spacing) + 2) * spacing
        i, j = np.meshgrid(k, k, indexing="ij")
        grid = np.stack([i.ravel(), j.ravel()], 1)
    layers, count, z = [], 0, 0.5 * d_max + 0.05
    while count < config.n:
        r = config.inner_radius(z, clearance)
        layer = grid if r is None else grid[np.hypot(*grid.T) <= r] + c
        if len(layer) == 0 and (r is None or r >= 0.5 * config.diameter - clearance):
            raise ValueError("the container is narrower than one lattice spacing")
        layers.append(np.column_stack([layer, np.full(len(layer), z)]))
        count += len(layer)
        z += spacing
    sites = np.concatenate(layers)
    sites = sites[np.lexsort((rng.random(len(sites)), sites[:, 2]))][:config.n]
    jitter = 0.5 * (spacing - d_max)
    return sites + rng.uniform(-jitter, jitter, sites.shape) * np.array([1.0, 1.0, 0.0]), z - spacing + 0.5 * d_max


def _scene(config, box_z, normal, friction, tangential_damping, integrator, limit_damping, rolling, twisting,
           compensated_positions=False):
    d_max = 1.0 + config.polydispersity
    common = dict(normal=normal, friction=friction, tangential_damping=tangential_damping, rotation=friction,
                  limit_damping=limit_damping, max_diameter=d_max, integrator=integrator,
                  monodisperse=config.polydispersity == 0, frozen_grains=False, rolling=rolling, twisting=twisting,
                  compensated_positions=compensated_positions)
    if config.container == "box" and config.side_walls:
        walls = (PlaneWall(), PlaneWall((1.0, 0.0, 0.0)), PlaneWall((-1.0, 0.0, 0.0)), PlaneWall((0.0, 1.0, 0.0)),
                 PlaneWall((0.0, -1.0, 0.0)))
        return (Scene(box=(config.lx, config.ly, box_z), boundary="free", walls=walls, **common),
                [0.0, 0.0, -config.lx, 0.0, -config.ly])
    if config.container == "box":
        return Scene(box=(config.lx, config.ly, box_z), boundary="periodic_xy", walls=(PlaneWall(),), **common), [0.0]
    c = 0.5 * config.diameter + 1.0
    walls, offsets = (PlaneWall(), CylinderWall((c, c))), [0.0, 0.5 * config.diameter]
    if config.container == "hopper":
        walls, offsets = walls + (ConeWall((c, c), 0.0, config.half_angle),), offsets + [0.5 * config.orifice]
    return Scene(box=(2 * c, 2 * c, box_z), boundary="free", walls=walls, **common), offsets


def build(config: PackConfig = PackConfig(), *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5, dt=1e-4,
          friction=True, normal="hooke", integrator="extrapolated", limit_damping=False, max_steps=200_000,
          ke=None, force_dt=False, dtype=None, progress=False, rolling=None, twisting=None,
          resistance=None, compensated_positions=False) -> Pack:
    """Fills the container and settles it (material as `chute.build`; parameters and the
    time step checked before any work). The fill: all at once on the loose lattice, or
    poured (config.pour_rate: `_pour`, from a region just above the top of that lattice).
    Settling stops once the translational kinetic energy per grain is below `ke` (mg d,
    checked every 2000 steps; default SETTLE_FRACTION x `packing.weight_energy` of these
    grains) or after max_steps (pour included). `compensated_positions`: positions with
    their rounding error carried (`Scene.compensated_positions`), which lets float32 hold
    stiff grains' weight overlaps."""
    if int(max_steps) != max_steps or max_steps < 0:
        raise ValueError(f"max_steps must be a whole number >= 0, got {max_steps}")
    if ke is not None and not ke > 0:
        raise ValueError(f"ke must be > 0 mg d (or None: SETTLE_FRACTION x the weight energy), got {ke}")
    p = config.polydispersity
    spacing = FILL_SPACING * (1.0 + p)
    rng = np.random.default_rng([config.seed, 3])
    position, top = _sites(config, rng, spacing)
    box_z = top + 2.0 + (POUR_LAYER if config.pour_rate or config.pour_fraction else 0.0)
    scene, offsets = _scene(config, float(np.ceil(box_z)), normal, friction,
                            bool(np.any(np.asarray(gamma_t) != 0)), integrator, limit_damping, rolling, twisting,
                            compensated_positions)
    params = make_params(scene, k_n=k_n, gamma_n=gamma_n, k_t=k_t, gamma_t=gamma_t, mu=mu, dt=dt,
                         gravity=(0.0, 0.0, -1.0), wall_offset=offsets, dtype=dtype, **(resistance or {}))
    extremes = np.array([1.0 - p, 1.0 + p])
    V.check_time_step(scene, params, extremes ** 3, 0.5 * extremes, np.zeros(2, bool), force=force_dt)
    diam = rng.uniform(1.0 - p, 1.0 + p, config.n) if p > 0 else np.ones(config.n)
    _check_resolution(scene, params, diam)
    basis = "given"
    if ke is None:
        ke = SETTLE_FRACTION * weight_energy(scene, params, diam ** 3, 0.5 * diam)
        basis = f"{SETTLE_FRACTION:g} x the elastic energy of a contact carrying one grain's weight"
    poured = config.pour_rate is not None or config.pour_fraction is not None
    if poured:
        position = I.park_sites(scene, 0, config.n)  # grains not yet poured wait parked
    wall = lining(config, top + 1.0) if config.rough else np.zeros((0, 3))
    if poured or config.rough:
        scene = dataclasses.replace(scene, frozen_grains=True)
    frozen = np.concatenate([np.full(config.n, poured), np.ones(len(wall), bool)])
    diam = np.concatenate([diam, np.full(len(wall), LINING)])
    state = init_state(scene, params, np.concatenate([position, wall]), 0.5 * diam, mass=diam ** 3, frozen=frozen,
                       force_dt=force_dt, dtype=dtype)
    pour_steps, waiting = 0, 0
    if poured:
        state, pour_steps, waiting = _pour(config, scene, params, state, rng, top + 1.0, int(max_steps), progress)
    state, steps, energy = settle(scene, params, state, int(max_steps) - pour_steps, ke=ke, progress=progress)
    steps += pour_steps
    escaped = _escaped(config, scene, params, state)
    if escaped:
        raise RuntimeError(f"{escaped} grains left the {config.container} while settling: the time step is too "
                           "large for the contacts (overlaps blew up)")
    settled = energy < ke and not waiting
    reason = (f"translational kinetic energy per grain {energy:.3g} mg d < {ke:.3g} ({basis}) after {steps} steps"
              if settled else
              f"the pour was still going after max_steps = {steps}: {waiting} of {config.n} grains not yet "
              "poured (raise max_steps or pour_rate)" if waiting else
              "no settling step ran (max_steps = 0)" if not steps else
              f"translational kinetic energy per grain {energy:.3g} mg d is still {energy / ke:.3g} x the "
              f"threshold {ke:.3g} ({basis}) after {steps} steps (raise max_steps)")
    return Pack(config, scene, params, state.replace(step=jnp.zeros_like(state.step)), steps, bool(settled), reason,
                float(ke))


def _check_resolution(scene, params, diam):
    """Refuses a precision whose round-off step of the contact geometry (eps x the
    container's largest extent; with compensated positions eps x the largest diameter,
    the branch vector's) is more than 1/MIN_RESOLVED of one grain's static weight overlap:
    the top grains' contacts would open and close by round-off, and the round-off noise
    keeps the pile's kinetic energy up (README, silbert2002's section)."""
    dtype = np.asarray(params.dt).dtype
    extent = scene.max_diameter if scene.compensated_positions else float(max(scene.box))
    resolution = float(np.finfo(dtype).eps) * extent
    overlap = weight_overlap(scene, params, diam ** 3, 0.5 * diam)
    if overlap < MIN_RESOLVED * resolution:
        what = "the contact geometry" if scene.compensated_positions else "positions in this container"
        raise ValueError(f"{dtype} resolves {what} to {resolution:.2g} d and one grain's "
                         f"weight is an overlap of {overlap:.2g} d, {overlap / resolution:.2g} round-off steps "
                         f"(at least {MIN_RESOLVED} needed): its contacts would be round-off; use float64 "
                         "(jaxdem pack's default; jax_enable_x64 and dtype=float64), compensated positions "
                         "(--compensated-positions) or softer grains")


def _pour(config, scene, params, state, rng, z_low, max_steps, progress):
    """Pours the parked grains (in index order) at free spots of the insertion region
    (the container's cross-section, z_low to z_low + POUR_LAYER; `insertion.free_spots`)
    with velocities drawn from config.pour_velocity. Every POUR_INTERVAL tau the grains
    due are inserted: rate x the elapsed time, or (pour_fraction) batches of
    pour_fraction x the region's volume / a grain's mean volume, one batch each time a
    grain starting at vz falls the region's height under g (LAMMPS `fix pour`'s rule);
    those that find no spot wait for the next interval. Returns (state, steps run,
    grains still waiting at max_steps)."""
    n, dt = config.n, float(params.dt)
    every = max(1, int(round(POUR_INTERVAL / dt)))
    vx_lo, vx_hi, vy_lo, vy_hi, vz = config.pour_velocity
    r = np.asarray(state.radius)
    index = np.arange(len(r))  # the pour's n grains first, then the lining (frozen throughout)
    if config.pour_fraction is not None:
        inner = config.inner_radius(z_low, 0.0)
        area = config.lx * config.ly if inner is None else np.pi * inner ** 2
        grain = np.pi / 6.0 * np.mean((2 * r[:n]) ** 3)
        batch = max(1, int(config.pour_fraction * area * POUR_LAYER / grain))
        fall = vz + np.sqrt(vz * vz + 2.0 * POUR_LAYER)  # tau to fall the region's height from vz, g = 1

        def due_by(t):
            return batch * (1 + int(t / fall))
    else:
        def due_by(t):
            return int(config.pour_rate * (t + every * dt))  # due by the end of this interval

    def sample(rng, radius):
        x, y = config.section_point(rng, radius, z_low + POUR_LAYER)
        return np.array([x, y, z_low + radius + rng.random() * (POUR_LAYER - 2 * radius)])

    inserted, steps = 0, 0
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n, desc="pouring", unit="grain", dynamic_ncols=True)
    try:
        while inserted < n and steps < max_steps:
            due = min(n, due_by(steps * dt)) - inserted
            if due > 0:
                x = np.asarray(state.position)
                present = (index < inserted) | (index >= n)
                spots = I.free_spots(rng, sample, x, r, present, r[inserted:inserted + due],
                                     wrap=(config.lx, config.ly) if scene.periodic[0] else None)
                k = len(spots)
                if k:
                    moved = (index >= inserted) & (index < inserted + k)
                    x = x.copy()
                    x[moved] = spots
                    v = np.zeros((len(r), 3))
                    v[moved] = np.column_stack([rng.uniform(vx_lo, vx_hi, k), rng.uniform(vy_lo, vy_hi, k),
                                                np.full(k, vz)])
                    state = I.teleport(scene, params, state, moved, x, index >= inserted + k, v)
                    inserted += k
                    if bar is not None:
                        bar.update(k)
            m = min(every, max_steps - steps)
            state, _, _ = run(scene, params, state, m, chunk=m)
            steps += m
    finally:
        if bar is not None:
            bar.close()
    return state, steps, n - inserted


def _escaped(config, scene, params, state) -> int:
    """Grains outside the closed container (below the floor, outside the round walls;
    parked grains of an unfinished pour not counted)."""
    x = np.asarray(state.position)[~np.asarray(state.frozen)]
    out = x[:, 2] < 0.0
    if config.side_walls:
        out |= (x[:, 0] < 0) | (x[:, 0] > config.lx) | (x[:, 1] < 0) | (x[:, 1] > config.ly)
    if config.container != "box":
        c = np.asarray(scene.walls[1].center)
        rho = np.hypot(x[:, 0] - c[0], x[:, 1] - c[1])
        out |= rho > np.array([config.inner_radius(max(z, 0.0), 0.0, lined=False) for z in x[:, 2]])
    return int(out.sum())


def measure(pack: Pack) -> dict:
    """The packing's numbers (JSON-ready): n, container, pour_rate and pour_fraction
    (None: all at once),
    phi (bulk slab BULK_MARGIN above the floor, or above a hopper's cone top z_1, to
    BULK_MARGIN below the top, the TOP_QUANTILE of the mobile grains' centre heights,
    over the whole footprint, a rough wall's lining included; NaN if the pile is
    thinner), z_mean, z_mean_no_rattlers, rattler_fraction and k_min (4 frictionless, 2
    frictional), pz, plastic_fraction (NaN frictionless), isostatic_z, ke_per_grain
    {translational, rotational} (mg d), settled, settled_reason and settle_threshold (mg
    d), time_tau (settling time), z_top."""
    scene, params, state = pack.scene, pack.params, pack.state
    net = A.contact_network(scene, params, state)
    frictional = scene.friction
    co = A.coordination(net, np.asarray(state.frozen), k_min=2 if frictional else 4)
    plastic = float("nan")
    if frictional:
        f_n = np.concatenate([net["pair_fn"], net["wall_fn"]])
        f_t = np.concatenate([net["pair_ft"], net["wall_ft"]])
        _, plastic = A.mobilisation(f_t, f_n, float(params.tangential.mu))
    z = np.asarray(state.position)[~np.asarray(state.frozen), 2]
    z_top = float(np.quantile(z, TOP_QUANTILE)) if len(z) else float("nan")
    lo, hi = pack.config.cone_top + BULK_MARGIN, z_top - BULK_MARGIN
    phi = A.slab_packing_fraction(state.position, state.radius, lo, hi, pack.config.area) if hi > lo else float("nan")
    trans, rot = (float(e) / pack.config.n for e in A.kinetic_energy(state))
    return dict(n=pack.config.n, container=pack.config.container, pour_rate=pack.config.pour_rate,
                pour_fraction=pack.config.pour_fraction, phi=phi,
                z_mean=co["z_mean"], z_mean_no_rattlers=co["z_mean_no_rattlers"],
                rattler_fraction=co["rattler_fraction"], k_min=co["k_min"], pz=co["pz"].tolist(),
                plastic_fraction=plastic,
                isostatic_z=A.ISOSTATIC_Z[bool(frictional)],
                ke_per_grain=dict(translational=trans, rotational=rot),
                settled=pack.settled, settled_reason=pack.reason, settle_threshold=pack.threshold,
                time_tau=pack.steps * float(params.dt),
                z_top=z_top)

