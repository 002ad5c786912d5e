"""Hopper discharge: open the orifice of a settled hopper and count the grains that leave.

The hopper (`scenes.container`, container "hopper") is closed by its floor, wall 0 at
z = 0; opening it moves that plane to z = -OPEN_DEPTH, out of every grain's reach (the
wall offset is a parameter, so the scene and its compiled step stay the same). The run
goes in intervals of `interval` tau; after each, every grain whose centre is below
z = -EXIT_DEPTH has left through the orifice (nothing else is below the orifice: the
cone is closed elsewhere) and is counted, then

- "recycle" (default): put back at rest on top of the pile, at a random spot in the
  cylinder `insertion.CLEARANCE` from every grain and the wall, so the fill stays and
  the rate becomes steady, or
- "remove": parked (`insertion.park_sites`: frozen, far below, out of every contact).

Either way no grain is lost: `counts` says how many went where, and `measure` checks
in = out + inside on the positions. Moved grains go through `insertion.teleport`.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from .. import analysis as A
from ..engine.rollout import initial_forces, run
from ..scene import Scene
from ..state import State
from . import insertion as I
from .container import Pack
from .container import measure as measure_pack

Mode = Literal["recycle", "remove"]
MODES = ("recycle", "remove")
OPEN_DEPTH = 1e3  # d: where the opened shutter goes
EXIT_DEPTH = 2.0  # d below the orifice: a grain centre lower than this has left
TRANSIENT = 0.2  # fraction of the run after the first discharge skipped before the rate is measured
CLOG_TIME = 2.0  # tau without a discharge, at the end of a run at least twice as long: clogged
BLOCKS = 8  # blocks of the measured part: the rate's standard error from their spread


@dataclasses.dataclass(frozen=True)
class Discharge:
    """A discharge run: the pack it started from, the scene and params it ran with (orifice
    open), the final state, the time (tau) at the end of each interval and the grains
    (and mass, m) discharged by then, the mode, and which grains are `parked` (removed:
    frozen, out of the flow)."""

    pack: Pack
    scene: Scene
    params: object
    state: State
    time: np.ndarray
    discharged: np.ndarray
    discharged_mass: np.ndarray
    mode: str
    parked: np.ndarray


def open_orifice(params):
    """The params with the shutter (wall 0) moved OPEN_DEPTH below the orifice."""
    return params.replace(wall_offset=params.wall_offset.at[0].set(-OPEN_DEPTH))


def _top_sampler(config, x, present):
    """Candidate spots on top of the pile: uniform over the cylinder's cross-section
    (`PackConfig.section_point`), 1 + p to 2 + p d above the highest present grain."""
    z = (x[present, 2].max() if present.any() else 0.0) + 1.0 + config.polydispersity

    def sample(rng, radius):
        return np.array([*config.section_point(rng, radius, z), z + rng.random()])
    return sample


def discharge(pack: Pack, time: float, interval: float = 0.1, mode: Mode = "recycle", seed: int = 0,
              progress=None) -> Discharge:
    """Opens the orifice of a hopper pack and runs `time` tau in intervals of `interval`
    tau, moving the grains that left after each (module docstring). `progress(t, n)` is
    called after each interval with the time and the grains discharged so far."""
    config = pack.config
    if config.container != "hopper":
        raise ValueError(f"discharge needs a hopper pack, got container {config.container!r}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    dt = float(pack.params.dt)
    steps = max(1, int(round(interval / dt)))
    intervals = int(round(time / (steps * dt)))
    if intervals < 1:
        raise ValueError(f"time must be at least one interval ({steps * dt:g} tau), got {time}")
    scene = pack.scene if mode == "recycle" else dataclasses.replace(pack.scene, frozen_grains=True)
    params = open_orifice(pack.params)
    rng = np.random.default_rng([seed, 7])
    state = initial_forces(scene, params, pack.state)  # without the shutter
    lining = np.asarray(pack.state.frozen)  # a rough hopper's wall grains
    parked = np.zeros(len(lining), bool)
    r, mass = np.asarray(state.radius), np.asarray(state.mass)
    times, counts, masses, total, total_mass = [], [], [], 0, 0.0
    for i in range(intervals):
        state, _, _ = run(scene, params, state, steps, chunk=steps)
        x = np.asarray(state.position)
        out = (x[:, 2] < -EXIT_DEPTH) & ~parked & ~lining
        if out.any():
            total, total_mass = total + int(out.sum()), total_mass + float(mass[out].sum())
            x = x.copy()
            if mode == "recycle":
                spots = I.free_spots(rng, _top_sampler(config, x, ~out & ~lining), x, r, ~out, r[out],
                                     attempts=10_000)
                if len(spots) < out.sum():
                    raise RuntimeError(f"no free spot on top of the pile for {out.sum() - len(spots)} recycled "
                                       "grains (the silo is full to its top?)")
                x[out] = spots
            else:
                x[out] = I.park_sites(scene, int(parked.sum()), int(out.sum()))
                parked = parked | out
            state = I.teleport(scene, params, state, out, x, parked | lining)
        times.append((i + 1) * steps * dt)
        counts.append(total)
        masses.append(total_mass)
        if progress is not None:
            progress(times[-1], total)
    return Discharge(pack, scene, params, state, np.asarray(times), np.asarray(counts), np.asarray(masses), mode,
                     parked)


def counts(run: Discharge) -> dict:
    """Grains by where they are, from the positions: inside (above the exit height, in
    the hopper or falling through the orifice; a rough wall's lining not counted),
    parked (removed), recycled (discharged and put back), and whether in = out + inside
    holds."""
    x, parked = np.asarray(run.state.position), run.parked
    lining = np.asarray(run.state.frozen) & ~parked
    inside = int(np.sum((x[:, 2] >= -EXIT_DEPTH) & ~parked & ~lining))
    n_discharged = int(run.discharged[-1]) if len(run.discharged) else 0
    removed = int(parked.sum())
    recycled = n_discharged - removed
    return dict(n_inside=inside, n_removed=removed, n_recycled=recycled,
                conserved=bool(run.pack.config.n + recycled == n_discharged + inside))


def measure(run: Discharge, transient: float = TRANSIENT, blocks: int = BLOCKS) -> dict:
    """The discharge's numbers (JSON-ready): rate and rate_sem (grains per tau),
    mass_rate and mass_rate_sem (m per tau), measured after the first discharge and the
    first `transient` fraction of the rest (`analysis.discharge_rate`) over rate_window
    (tau); n_discharged; clogged (`analysis.clogged`: nothing left during the last
    CLOG_TIME tau; None for runs shorter than 2 CLOG_TIME); series (time and
    cumulative discharged grains per interval); the counts; the orifice (and
    free_orifice, narrower with a rough lining), rough, diameter and half-angle;
    time_tau; mode; and phi_bulk of the pack before opening."""
    rate, sem = A.discharge_rate(run.time, run.discharged, transient, blocks)
    mass_rate, mass_sem = A.discharge_rate(run.time, run.discharged_mass, transient, blocks)
    c = run.pack.config
    return dict(rate=rate, rate_sem=sem, mass_rate=mass_rate, mass_rate_sem=mass_sem,
                rate_window=[A.rate_window_start(run.time, run.discharged, transient), float(run.time[-1])],
                n_discharged=int(run.discharged[-1]), n=c.n, **counts(run),
                clogged=A.clogged(np.concatenate([[0.0], run.time]), np.concatenate([[0], run.discharged]),
                                  CLOG_TIME),
                series=dict(time=run.time.tolist(), discharged=run.discharged.tolist()),
                orifice=c.orifice, free_orifice=c.free_orifice, rough=c.rough, diameter=c.diameter,
                half_angle=c.half_angle, mode=run.mode,
                time_tau=float(run.time[-1]), transient=transient, phi_bulk=measure_pack(run.pack)["phi"])
