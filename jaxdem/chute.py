"""Chute flow down an inclined plane (Silbert et al. 2001): building, running, sweeping.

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
import json
import time
import warnings
from typing import Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np

from . import measure as M
from . import validate as V
from .params import Params, make_params
from .scene import PlaneWall, Scene
from .simulate import init_state, run, stack_states
from .state import State

PHI_NOMINAL = 0.58           # packing fraction of a settled pile, sets N from h
ROUGH_BASE_THICKNESS = 1.2   # d, slab of the random packing kept as the rough base
FILL_SPACING = 1.05          # lattice spacing of the random fill, in max diameters (phi 0.45)
SETTLE_KE = 1e-5            # translational kinetic energy per grain (mg d) judged settled

Base = Literal["rough", "ordered", "smooth"]


@dataclasses.dataclass(frozen=True)
class ChuteConfig:
    """Geometry of a chute (lengths in d, angle in degrees)."""

    theta: float = 24.0
    height: float = 20.0
    lx: float = 20.0
    ly: float = 10.0
    base: Base = "rough"
    polydispersity: float = 0.0
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.theta < 90.0:
            raise ValueError(f"theta must be in [0, 90) degrees, got {self.theta}")
        if not self.height > 0:
            raise ValueError(f"height must be > 0 (in d), got {self.height}")
        if self.base not in ("rough", "ordered", "smooth"):
            raise ValueError(f"base must be 'rough', 'ordered' or 'smooth', got {self.base!r}")
        if not 0.0 <= self.polydispersity < 0.5:
            raise ValueError(f"polydispersity must be in [0, 0.5), got {self.polydispersity}")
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


def _loose_lattice(rng, lx, ly, z_start, n, spacing, jitter):
    """n points on a jittered simple-cubic lattice filling (lx, ly) from z_start up,
    in random order of the lattice sites of each layer."""
    nx, ny = int(lx // spacing), int(ly // spacing)
    if nx < 1 or ny < 1:
        raise ValueError(f"box ({lx}, {ly}) is smaller than one lattice spacing {spacing}")
    n_layers = -(-n // (nx * ny))
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(n_layers), indexing="ij")
    sites = np.stack([(i.ravel() + 0.5) * lx / nx, (j.ravel() + 0.5) * ly / ny,
                      z_start + k.ravel() * spacing], axis=1)
    sites = sites[np.lexsort((rng.random(len(sites)), sites[:, 2]))][:n]
    return sites + rng.uniform(-jitter, jitter, size=sites.shape)


def _kinetic_energy(state):
    """Translational kinetic energy per mobile grain (mg d; m = 1 for d = 1 as in SETTLE_KE)."""
    v = np.asarray(state.velocity)[~np.asarray(state.frozen)]
    return 0.5 * float(np.mean(np.sum(v * v, axis=1))) if len(v) else 0.0


def _settle(scene, params, state, max_steps, chunk=2000, ke=SETTLE_KE, progress=False):
    """Runs until translational kinetic energy per mobile grain < `ke` (mg d, checked per
    chunk) or max_steps, with a progress bar if asked. Returns (state, steps, energy
    per grain at the end, inf if no step ran: a fill at rest is not settled)."""
    done, energy = 0, float("inf")
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=max_steps, desc="settling", unit="step", dynamic_ncols=True)
    try:
        while done < max_steps and not energy < ke:  # at least one chunk
            n = min(chunk, max_steps - done)
            state, _, _ = run(scene, params, state, n, chunk=n)
            done += n
            energy = _kinetic_energy(state)
            if bar is not None:
                bar.set_postfix_str(f"KE/grain = {energy:.2g} mg d (settled below {ke:g})")
                bar.update(n)
    finally:
        if bar is not None:
            bar.close()
    return state, done, energy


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
    x = _loose_lattice(rng, lx, ly, 0.6, n, FILL_SPACING, 0.04)
    state = init_state(scene, params, x, 0.5)
    state, _, _ = _settle(scene, params, state, max_steps=40_000, ke=1e-3)  # structure only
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
           rolling=None, twisting=None):
    walls = (PlaneWall(),) if config.base == "smooth" else ()
    return Scene(box=(config.lx, config.ly, box_z), boundary="periodic_xy", normal=normal,
                 friction=friction, tangential_damping=tangential_damping, rotation=friction,
                 limit_damping=limit_damping, walls=walls, max_diameter=config.max_diameter,
                 integrator=integrator, monodisperse=config.polydispersity == 0,
                 frozen_grains=config.base != "smooth", rolling=rolling, twisting=twisting)


def build(config: ChuteConfig = ChuteConfig(), *, k_n=2e5, gamma_n=50.0, k_t=None, gamma_t=0.0, mu=0.5,
          dt=1e-4, friction=True, normal="hooke", integrator="extrapolated", limit_damping=False,
          settle_steps=100_000, force_dt=False, dtype=None, progress=False, rolling=None, twisting=None,
          resistance=None) -> Chute:
    """Builds a chute: base, random fill, settling under normal gravity, tilt.

    Material defaults are the Silbert reference grain (k_n = 2e5 mg/d, gamma_n = 50/tau,
    k_t = 2/7 k_n, gamma_t = 0, mu = 0.5, dt = 1e-4 tau). `friction=False` gives a
    frictionless scene (no history, no rotation; mu, k_t, gamma_t unused); gamma_t = 0
    (the default) one without the tangential dashpot (`Scene.tangential_damping`).
    Parameters and time step are checked before any work (`force_dt`: accept a time
    step `validate.check_time_step` refuses). `rolling`, `twisting`, `resistance`: the
    resistance sub-models and their parameters (`collide.collision_setup`). `settle_steps` bounds the
    settling run (it stops earlier once the translational kinetic energy per grain is
    below SETTLE_KE); a pile still moving then is built with a warning that says how far
    it is from settled, and `Chute.settled` False. `progress`: a bar for the settling.
    """
    p = config.polydispersity
    mean_d3 = 1.0 + p * p if p > 0 else 1.0  # <d^3> for d uniform in [1-p, 1+p]
    n_flow = int(round(config.height * config.lx * config.ly * PHI_NOMINAL / (np.pi / 6 * mean_d3)))
    spacing = FILL_SPACING * config.max_diameter
    # z extent laying out the cell list (from the config alone, so every seed has the same scene)
    per_layer = int(config.lx // spacing) * int(config.ly // spacing)
    box_z = float(np.ceil(max(2.0 + spacing * (1 + -(-n_flow // per_layer)), 4.0 * (config.max_diameter + 0.2))))
    scene = _scene(config, friction, bool(np.any(np.asarray(gamma_t) != 0)), normal, integrator, limit_damping, box_z,
                   rolling, twisting)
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
        base = rough_base(config.lx, config.ly, config.seed)
    elif config.base == "ordered":
        base = ordered_base(config.lx, config.ly)
    else:
        base = np.zeros((0, 3))
    z_base = 0.0
    z_fill = (base[:, 2].max() if len(base) else -0.5) + 0.5 + 0.6 * spacing
    fill = _loose_lattice(rng, config.lx, config.ly, z_fill, n_flow, spacing,
                          0.5 * (spacing - config.max_diameter))
    diam = rng.uniform(1.0 - p, 1.0 + p, n_flow) if p > 0 else np.ones(n_flow)
    position = np.concatenate([base, fill])
    radius = np.concatenate([np.full(len(base), 0.5), 0.5 * diam])
    frozen = np.concatenate([np.ones(len(base), bool), np.zeros(n_flow, bool)])
    state = init_state(scene, params, position, radius, frozen=frozen, force_dt=force_dt, dtype=dtype)
    state, settled_in, energy = _settle(scene, params, state, settle_steps, progress=progress)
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


def tilt(chute: Chute, theta) -> Chute:
    """The same chute at another tilt angle (degrees); its flow time restarts at 0
    unless the angle is unchanged."""
    config = dataclasses.replace(chute.config, theta=float(theta))
    return dataclasses.replace(chute, config=config, flow_time=chute.flow_time if config == chute.config else 0.0,
                               params=chute.params.replace(gravity=gravity(theta).astype(chute.params.gravity.dtype)))


def _shard_batch(tree, n_members):
    """Places a batched pytree with its leading axis split over all JAX devices (the
    batch is padded by repeating the last member to a multiple of the device count).
    Returns (tree, padded batch size)."""
    devices = jax.devices()
    if len(devices) == 1:
        return tree, n_members
    pad = -n_members % len(devices)
    if pad:
        tree = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]), tree)
    mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.device_put(tree, sharding), n_members + pad


def _members(chutes, thetas):
    """The members of an ensemble, seed-major: each chute tilted to every theta."""
    return [tilt(c, t) for c in chutes for t in (thetas if thetas is not None else [c.config.theta])]


def ensemble(chutes, thetas=None):
    """Stacks chutes (same scene; e.g. different seeds) into one batch, optionally each at
    every tilt angle in `thetas` (members ordered seed-major). Returns (scene, params,
    state, list of (seed, theta) per member)."""
    members = _members(chutes, thetas)
    scene = members[0].scene
    if any(c.scene != scene for c in members):
        raise ValueError("chutes of one ensemble must share a scene (box, base, material switches)")
    state = stack_states(scene, [c.state for c in members])
    params = jax.tree.map(lambda *a: jnp.stack(a), *[c.params for c in members])
    return scene, params, state, [(c.config.seed, c.config.theta) for c in members]


def run_chute(chute: Chute, n_steps: int, *, sample_every: int = 1000, dz: float = 1.0,
              window: Optional[int] = None, average_last: float = 0.5, writer=None,
              snapshot_every: Optional[int] = None, progress: bool = False, thetas=None, seeds=None,
              resume: Optional[dict] = None, profile_every: int = 50):
    """Runs a chute (or a tilt/seed ensemble) and measures it.

    Every `sample_every` steps (one jitted chunk) the bulk series (mean_vx,
    kinetic_energy, flow_rate) are taken; the slab sums behind the profiles (density,
    velocity, temperature, stress) are taken inside the compiled chunk every
    `profile_every` steps (the contact stress fluctuates on the collision time,
    ~50 steps at the reference dt: sparse snapshots of it are a noisy time average).
    Profiles are averaged over the last `average_last` fraction of the samples (the
    averaging window); the regime is `measure.steady_flow` on the mean-velocity series
    (windows of `window` samples, default a fifth of the samples, at least 1) and on the
    window's blocks (slab sums per block, each slab's mass and x momentum at the block
    boundaries: the trend, the momentum balance and their errors).

    Args:
      thetas: tilt angles (degrees) for an ensemble over the same settled pile in one
        compiled call (leading batch axis; sharded over JAX devices when there are
        several); `seeds`: more `Chute`s (other seeds) to include, each at every theta.
      writer: an `io.RunFile` receiving series and profile windows after every chunk,
        a restart checkpoint after every chunk (with the measurement accumulators), so an
        interrupted run keeps everything done and `resume_chute` continues it, and
        (single systems) snapshots every `snapshot_every` steps.
      resume: internal, from `resume_chute`: {"series": earlier rows, "extra": the
        checkpoint's accumulators, and for an ensemble "batch": (params, state, members)};
        `chute.state` is then the checkpointed state (the first member's).
    Returns:
      dict (numpy) with series, profiles, and per run (lists for an ensemble) the
      `summarize` scalars (mean_vx, regime, regime_reason, ...) and settled, plus
      particle_steps_per_s (NaN for a one-chunk run: the first chunk compiles) and the
      final state.
    """
    if n_steps < sample_every or sample_every < 1:
        raise ValueError(f"n_steps ({n_steps}) must be >= sample_every ({sample_every}) >= 1")
    if profile_every < 1 or sample_every % profile_every:
        raise ValueError(f"sample_every ({sample_every}) must be a multiple of profile_every ({profile_every}) >= 1")
    cfg = chute.config
    area = cfg.lx * cfg.ly
    n_bins = int(np.ceil((chute.scene.box[2] + 2.0) / dz))
    batched = thetas is not None or seeds is not None or (resume or {}).get("batch") is not None
    if batched:
        if resume is not None:  # a sweep's checkpoint
            scene, (params, state, members) = chute.scene, resume["batch"]
            member_chutes = [chute] * len(members)  # the file's settling and flow time
        else:
            scene, params, state, members = ensemble([chute] + list(seeds or []), thetas)
            member_chutes = _members([chute] + list(seeds or []), thetas)
        n_members = len(members)
        params, _ = _shard_batch(params, n_members)
        state, _ = _shard_batch(state, n_members)
    else:
        scene, params, state = chute.scene, chute.params, chute.state
    # host copies: inside the sharded map a device array's sharding would not match
    material = jax.tree.map(lambda a: np.asarray(a)[0], params) if batched else params
    if batched:
        _check_shared_material(params)
    observe = lambda s: M.slab_sums(scene, material, s, chute.z_base, dz, n_bins)
    series_fn = lambda s: M.bulk_series(s, area)
    if batched:
        series_fn = jax.vmap(series_fn)
    per_sample = sample_every // profile_every
    n_samples = n_steps // sample_every
    first_avg = int(np.floor(n_samples * (1.0 - average_last)))
    # the averaging window's blocks (trend and errors of the steady-flow criterion): slab
    # sums per block, and each slab's mass and x momentum at the block boundaries
    bounds = M.block_bounds(first_avg, n_samples)
    blocks = [None] * (len(bounds) - 1)
    edge_of = lambda s: M.slab_mass_momentum(jax.tree.map(lambda a: a[:n_members], s) if batched else s,
                                             chute.z_base, dz, n_bins)
    edges = np.full((n_members, len(bounds), 2, n_bins) if batched else (len(bounds), 2, n_bins), np.nan)
    series, acc, window_acc = [], None, None
    start = 0
    if resume is not None:
        start = int(chute.state.step)
        if start % sample_every or start > n_steps:
            raise ValueError(f"checkpoint step {start} is not a sample boundary of {sample_every} within {n_steps}")
        old = resume["series"]
        series = [{key: old[key][r] for key in old} for r in range(start // sample_every)]
        acc, window_acc = (_unflatten(resume["extra"], name) for name in ("acc", "window"))
        blocks = [_unflatten(resume["extra"], f"block{b}") for b in range(len(blocks))]
        if "edges/mass" in resume["extra"]:  # (absent in files of older versions: no steady verdict then)
            edges = np.stack([resume["extra"]["edges/mass"], resume["extra"]["edges/momentum_x"]], axis=-2)
    elif first_avg == 0:
        edges[..., 0, :, :] = edge_of(state)
    window = window or max(n_samples // 5, 1)
    n_mobile = int(np.sum(~np.asarray(chute.state.frozen)))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_steps, initial=start, unit="step", dynamic_ncols=True)
    timing = dict(t0=None, steps=0)
    dt = float(np.asarray(params.dt).reshape(-1)[0])

    def on_chunk(done, s, obs):
        nonlocal acc, window_acc
        done += start
        if timing["t0"] is None:  # the first chunk includes compilation
            timing["t0"] = time.perf_counter()
        else:
            timing["steps"] += sample_every
        k = done // sample_every
        ser = {key: np.asarray(v) for key, v in series_fn(s).items()}
        ser["time"] = np.asarray(done * dt)
        series.append(ser)
        sums = jax.tree.map(lambda a: jnp.sum(a, axis=0), obs)  # over the chunk's profile samples
        if k > first_avg:
            acc = M.add_sums(acc, sums)
            b = int(np.searchsorted(bounds, k - 1, side="right")) - 1  # the block of sample k - 1
            blocks[b] = M.add_sums(blocks[b], sums)
        if k in bounds:
            edges[..., int(np.searchsorted(bounds, k)), :, :] = edge_of(s)
        window_acc = M.add_sums(window_acc, sums)
        if writer is not None:
            writer.append_series({key: np.asarray(v)[None] for key, v in ser.items()})
            if k % window == 0:
                writer.append_profiles(_profiles(window_acc, window * per_sample, batched))
            if not batched and snapshot_every and done % snapshot_every == 0:  # snapshots are per system
                writer.write_snapshot(s, done * dt)
            real = jax.tree.map(lambda a: a[:n_members], s) if batched else s  # without the shard padding
            writer.write_checkpoint(real, extra={**_flatten(acc, "acc"), **_flatten(window_acc, "window"),
                                                 **{k: v for b, su in enumerate(blocks)
                                                    for k, v in _flatten(su, f"block{b}").items()},
                                                 "edges/mass": edges[..., 0, :], "edges/momentum_x": edges[..., 1, :]})
        if k % window == 0:
            window_acc = None
        if bar is not None:
            el = time.perf_counter() - timing["t0"]
            rate = n_mobile * timing["steps"] * (n_members if batched else 1) / el if el > 0 else float("nan")
            bar.set_postfix_str(f"t={done * dt:.2f} tau, "
                                + (f"{rate:.3g} particle-steps/s" if timing["steps"] else "first chunk, compiling"))
            bar.update(sample_every)

    def _profiles(sums, n, is_batch):
        prof = lambda su: M.profiles(su, n, chute.z_base, dz, area)
        if not is_batch:
            return prof(sums)
        per = [prof(jax.tree.map(lambda a: a[b], sums)) for b in range(n_members)]
        return {key: per[0][key] if key == "z" else np.stack([p[key] for p in per]) for key in per[0]}

    try:
        final, _, regrowths = run(scene, params, state, n_samples * sample_every - start, chunk=sample_every,
                                  ensemble=batched, progress=on_chunk, observe=observe,
                                  observe_every=profile_every, keep_observations=False)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - timing["t0"] if timing["t0"] is not None else float("nan")
    ser = {key: np.stack([s[key] for s in series]) for key in series[0]}
    n_avg = n_samples - first_avg
    prof = _profiles(acc, n_avg * per_sample, batched)
    rate = n_mobile * timing["steps"] * (n_members if batched else 1) / elapsed if timing["steps"] else float("nan")
    block_prof = [None if su is None else _profiles(su, (b1 - b0) * per_sample, batched)
                  for su, b0, b1 in zip(blocks, bounds[:-1], bounds[1:])]
    evidence = dict(time=ser["time"], first=first_avg, edge_times=bounds * sample_every * dt, dt=dt)
    member = lambda d, b: None if d is None else {k: v if k == "z" else v[b] for k, v in d.items()}
    out = dict(series=ser, profiles=prof, state=final, regrowths=regrowths, particle_steps_per_s=rate,
               n_mobile=n_mobile, dz=dz, window=window, sample_every=sample_every)
    if batched:
        per = [summarize(member(prof, b), ser["mean_vx"][:, b], window, t, flow_time=member_chutes[b].flow_time,
                         block_profiles=[member(p, b) for p in block_prof], edges=edges[b], **evidence)
               for b, (_, t) in enumerate(members)]
        out.update({key: [p[key] for p in per] for key in per[0]})
        out.update(members=members, settled=[c.settled for c in member_chutes])
    else:
        out.update(summarize(prof, ser["mean_vx"], window, cfg.theta, flow_time=chute.flow_time,
                             block_profiles=block_prof, edges=edges, **evidence), settled=chute.settled)
    return out


def _check_shared_material(params):
    """The profile sums of an ensemble use one material: members may differ in gravity only."""
    rest = params.replace(gravity=jnp.zeros_like(params.gravity))
    if not all(bool(np.all(np.asarray(a) == np.asarray(a)[:1])) for a in jax.tree.leaves(rest)):
        raise ValueError("run_chute ensembles must share the material parameters (members may differ in theta only)")


def summarize(prof, mean_vx, window, theta, *, time, first, flow_time=0.0, block_profiles=(), edges=None,
              edge_times=None, dt=None):
    """Run scalars from averaged profiles and the mean-velocity series: mean_vx (last
    window), regime and regime_reason (`measure.steady_flow`), h (free surface above the
    base, phi at half maximum), phi_bulk and stress_ratio (bulk slabs: 3 d from base and
    surface; NaN if the pile is thinner), inertia (the x-momentum change of the grains
    above the bulk planes over their weight, the term that completes the momentum balance
    -sigma_xz/sigma_zz = tan(theta) - inertia; NaN without bulk slabs), bagnold_A and
    bagnold_r2 (fit over the pile), theta, flow_time (tau of flow at the end of the run).

    Args:
      time, first: the series' times (tau) and the averaging window's first sample.
      block_profiles, edges, edge_times: the window's blocks (`measure.block_bounds`):
        averaged profiles per block, `measure.slab_mass_momentum` at the block
        boundaries (n_blocks + 1, 2, n_bins) and their times (tau).
    """
    _, surface = M.pile_extent(prof)
    bulk = M.bulk_slice(prof, 0.0, surface)
    inside = (prof["z"] > 0) & (prof["z"] < surface)
    try:
        a, r2 = M.bagnold_fit(prof["z"][inside], prof["vx"][inside], surface)
    except ValueError:
        a, r2 = float("nan"), float("nan")
    w = M.window_means(mean_vx, window)
    ratio_of = lambda p: float(-np.sum(p["sigma_xz"][bulk]) / np.sum(p["sigma_zz"][bulk])) if bulk.any() else np.nan
    ratio = ratio_of(prof)
    inertia = ratio_blocks = inertia_blocks = None
    if bulk.any() and edges is not None and np.all(np.isfinite(edges)) and all(p is not None for p in block_profiles):
        inertia = M.inertia_above(edges[[0, -1]], edge_times[[0, -1]], bulk, theta)  # planes: bulk slabs' lower edges
        inertia_blocks = [M.inertia_above(edges[j:j + 2], edge_times[j:j + 2], bulk, theta)
                          for j in range(len(block_profiles))]
        ratio_blocks = [ratio_of(p) for p in block_profiles]
    regime = M.steady_flow(time, mean_vx, first, h=surface, theta=theta, flow_time=flow_time, ratio=ratio,
                           ratio_blocks=ratio_blocks, inertia=inertia, inertia_blocks=inertia_blocks,
                           window=window, dt=dt)
    return dict(mean_vx=float(w[-1]) if len(w) else float(np.mean(mean_vx)), regime=regime.regime,
                regime_reason=regime.reason, h=surface,
                phi_bulk=float(np.mean(prof["phi"][bulk])) if bulk.any() else float("nan"),
                stress_ratio=ratio, inertia=float("nan") if inertia is None else inertia,
                bagnold_A=a, bagnold_r2=r2, theta=float(theta), flow_time=float(flow_time + time[-1]))


def _flatten(sums, name):
    return {} if sums is None else {f"{name}/{k}": np.asarray(v) for k, v in sums.items()}


def _unflatten(extra, name):
    got = {k.split("/", 1)[1]: jnp.asarray(v) for k, v in extra.items() if k.startswith(name + "/")}
    return got or None


def run_meta(chute: Chute, n_steps: int, *, sample_every: int = 1000, dz: float = 1.0,
             snapshot_every: Optional[int] = None, profile_every: int = 50, thetas=None, seeds=None,
             average_last: float = 0.5, float64: bool = False) -> dict:
    """Root attributes of a `jaxdem chute` / `jaxdem sweep` run file: everything
    `resume_chute` needs to continue the `run_chute` call with these arguments."""
    meta = dict(job="sweep" if thetas is not None else "chute", config=json.dumps(dataclasses.asdict(chute.config)),
                steps=n_steps, sample_every=sample_every, dz=dz, z_base=chute.z_base,
                settle_steps=chute.settle_steps, settled=bool(chute.settled), flow_time=float(chute.flow_time),
                snapshot_every=snapshot_every or 0, float64=bool(float64), profile_every=profile_every,
                average_last=average_last)
    if thetas is not None:
        meta["thetas"] = np.asarray(thetas, float)
    if seeds is not None:
        meta["seeds"] = np.asarray(seeds)
    return meta


def load_chute(path):
    """The `Chute` of a run file (its scene, parameters, checkpoint state, config, base
    height, settling, and flow time behind the checkpoint: the run's own flow_time
    attribute plus the checkpoint's steps; a sweep file's state keeps its member axis)
    and the file's contents (`io.read_run`: meta, series, ...). Returns (chute, run_file)."""
    from . import io
    scene, params, state = io.load_checkpoint(path)
    run_file = io.read_run(path)
    meta = run_file["meta"]
    config = ChuteConfig(**json.loads(meta["config"]))
    step = int(np.asarray(state.step).reshape(-1)[0])
    flow_time = float(meta.get("flow_time", 0.0)) + step * float(params.dt)
    return Chute(config, scene, params, state, float(meta["z_base"]), int(meta["settle_steps"]),
                 bool(meta.get("settled", True)), flow_time), run_file


def resume_chute(path, progress: bool = False):
    """Continues an interrupted `jaxdem chute` or `jaxdem sweep` run from its HDF5
    checkpoint, appending to the same file; bit-identical to the uninterrupted run.
    Returns the `run_chute` result."""
    from . import io
    chute, run_file = load_chute(path)
    meta, config, state = run_file["meta"], chute.config, chute.state
    if meta.get("job") not in ("chute", "sweep"):
        raise ValueError(f"{path}: not a chute or sweep run file (job = {meta.get('job')!r})")
    batch = None
    if meta["job"] == "sweep":
        thetas = [float(t) for t in np.atleast_1d(meta["thetas"])]
        seeds = [int(v) for v in np.atleast_1d(meta.get("seeds", config.seed))]
        members = [(seed, t) for seed in seeds for t in thetas]
        if state.position.ndim != 3 or state.position.shape[0] != len(members):
            raise ValueError(f"{path}: the checkpoint does not hold the {len(members)} sweep members")
        member_params = jax.tree.map(lambda *a: jnp.stack(a), *[tilt(chute, t).params for _, t in members])
        batch = (member_params, state, members)  # run_chute shards them over the devices
        chute = dataclasses.replace(chute, state=jax.tree.map(lambda a: a[0], state))
    chute = dataclasses.replace(chute, flow_time=float(meta.get("flow_time", 0.0)))  # run_chute counts the run
    extra = io.load_checkpoint_extra(path)
    with io.RunFile(path, mode="a") as writer:
        res = run_chute(chute, int(meta["steps"]), sample_every=int(meta["sample_every"]), dz=float(meta["dz"]),
                        writer=writer, snapshot_every=int(meta["snapshot_every"]) or None, progress=progress,
                        profile_every=int(meta["profile_every"]),
                        average_last=float(meta.get("average_last", 0.5)),
                        resume=dict(series=run_file["series"], extra=extra, batch=batch))
        writer.write_final(res["profiles"], summary_of(res))
    return res


SUMMARY_KEYS = ("mean_vx", "regime", "regime_reason", "phi_bulk", "bagnold_A", "bagnold_r2", "stress_ratio",
                "inertia", "h", "theta", "flow_time", "settled")


def summary_of(result) -> dict:
    """The JSON-ready summary of a `run_chute` result (the CLI's `--json` keys):
    SUMMARY_KEYS (lists for an ensemble, with members: [seed, theta] each),
    particle_steps_per_s, n_grains (mobile per member),
    regrowths, and the averaged profiles z, vx, phi (per member for an ensemble)."""
    out = {k: result[k] for k in SUMMARY_KEYS}
    if "members" in result:
        out["members"] = [list(m) for m in result["members"]]
    prof = result["profiles"]
    out.update(particle_steps_per_s=result["particle_steps_per_s"], n_grains=result["n_mobile"],
               regrowths=result["regrowths"], z=prof["z"],
               vx=prof["vx"], phi=prof["phi"])
    return _jsonable(out)


def _jsonable(x):
    """Lists, floats and strings only; NaN becomes None (JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in (x.tolist() if isinstance(x, np.ndarray) else x)]
    if isinstance(x, str) or x is None:
        return x
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    x = float(x)
    return x if np.isfinite(x) else None
