"""The h_stop rows of a flow-rule fit: the angle at which a layer of the row's thickness
stops when the incline is lowered slowly (h_stop(theta) is the inverse of theta_r(h), the
angle at which a pile of thickness h stops: Silbert, Landry & Grest 2003; docs/physics.md).

An h_stop row (theta_deg, h_stop) says: at theta_deg a layer thinner than h_stop does not
flow. Its prediction is the stop angle theta_stop of a pile of thickness h_stop (one per
seed, in the fit's box and base): the flow developed at theta_deg + `stop_margin`
(`ChuteSetup`), the tilt is then lowered at `stop_rate` degrees per tau in steps of one
sample (`sample_every` steps at a fixed angle), down to theta_deg - `stop_margin`. The
layer has stopped at the first sample whose mean x velocity of the mobile grains is
below STOP_VELOCITY; theta_stop interpolates linearly in angle between that sample and
the one before it. The row's residual is theta_stop - theta_deg (degrees): at the fitted
coefficients the layers stop where the data say. A layer that stopped already before the
ramp, or had not stopped at its end, has no stop angle inside the ramp: the ramp's end it
passed counts in its place (a censored value: the residual has the right sign and at
least that size), and the row's evidence is missing (`steady` False with the reason,
which withholds `converged`).

The prediction is the mean over the seeds; its error s / sqrt(n_seeds) (s their spread,
ddof 1), and at least the angle step of one sample (the ramp's resolution). The measured
angle depends on the rate (a faster ramp stops lower: the layer needs time to come to
rest); `stop_rate` is part of what is predicted.

Warm start: each evaluation starts from the state its members had at the start of the
previous ramp (flowing at theta_deg + stop_margin), runs `relax_steps` there at the new
coefficients (the first evaluation `develop_steps` from the settled pile) and keeps that
state as the next start; the ramp runs on from it.
"""
from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem.backend import shard_batch
from jaxdem.engine.rollout import run
from jaxdem.scenes import chute as CH

from .chutes import ChuteModel, Evaluation, show_point
from .flow_gradients import THETA, mean_vx, with_parameters

STOP_VELOCITY = 0.05  # d/tau: a layer moving slower than this has stopped (flowing layers move at ~0.3-2)


def stop_angle(thetas, velocities, v_stop=STOP_VELOCITY):
    """The stop angle of a ramp: `thetas` (n,) the angle of each sample (decreasing),
    `velocities` (n,) the mean x velocity at its end. Returns (angle, reason): the angle
    interpolated between the last sample at or above `v_stop` and the first below it
    (reason ''); the first angle when the layer was below it from the first sample
    (stopped before the ramp), the last when it never went below it, with the reason."""
    v = np.asarray(velocities, float)
    t = np.asarray(thetas, float)
    below = np.flatnonzero(v < v_stop)
    if not len(below):
        return float(t[-1]), (f"still moving at theta = {t[-1]:.4g} deg (<v_x> = {v[-1]:.3g} d/tau): the ramp "
                              "ended first")
    k = int(below[0])
    if k == 0:
        return float(t[0]), (f"stopped before the ramp (<v_x> = {v[0]:.3g} d/tau at theta = {t[0]:.4g} deg): raise "
                        "--stop-margin")
    f = (v[k - 1] - v_stop) / (v[k - 1] - v[k])
    return float(t[k - 1] + f * (t[k] - t[k - 1])), ""


class StopModel(ChuteModel):
    """The piles of the h_stop rows, grouped by thickness (one compiled ensemble per
    group: every seed's pile at each of the group's angles); `measure` runs their ramps."""

    GROUP = "stops"
    LABEL = " (an h_stop row)"

    @staticmethod
    def rows(targets):
        return targets.stop_theta_deg.tolist(), targets.stop_h.tolist()

    @staticmethod
    def start_angle(setup, theta):
        return theta + setup.stop_margin

    def extend(self, ev: Evaluation, point: dict, progress=None) -> Evaluation:
        """`ev` (the flow rows at `point`) with the h_stop rows' stop angles appended."""
        t0 = time.perf_counter()
        theta, sem, stopped, reasons, steps, per_seed = self.measure(point, progress)
        return dataclasses.replace(ev, mean_vx=np.concatenate([ev.mean_vx, theta]),
                                   per_seed=np.concatenate([ev.per_seed, np.asarray(per_seed, float).T], axis=1),
                                   sem=np.concatenate([ev.sem, sem]), steady=np.concatenate([ev.steady, stopped]),
                                   reasons=ev.reasons + reasons, particle_steps=ev.particle_steps + steps,
                                   simulations=ev.simulations, wall_time=ev.wall_time + time.perf_counter() - t0)

    def measure(self, point: dict, progress=None):
        """Per h_stop row: stop angle (degrees; mean over seeds), its error, stopped (every
        seed's layer), the first failing member's reason; the particle-steps run; and per
        row the seeds' stop angles (a list per row, in seed order)."""
        s = self.setup
        n = len(self.targets.stop_h)
        lead = s.develop_steps if self.evaluations == 0 else s.relax_steps
        dt = float(np.asarray(self.members[0][0].params.dt))
        step_deg = s.stop_rate * s.sample_every * dt  # the angle lowered per sample
        n_ramp = int(np.ceil(2.0 * s.stop_margin / step_deg - 1e-9))  # (not one more for a rounding error)
        angles = [[] for _ in range(n)]
        reasons = [""] * n
        stopped = np.ones(n, bool)
        particle_steps = 0
        for g, chutes in enumerate(self.members):
            chutes = [dataclasses.replace(c, params=with_parameters(c.params, point)) for c in chutes]
            if progress is not None:
                progress(f"{show_point(point)}: h_stop rows, h = {self.heights[g]:g} d, {len(chutes)} members, "
                         f"{lead} steps and a ramp of at most {n_ramp * s.sample_every} steps")
            scene, params, state, _ = CH.ensemble(chutes)
            size = len(chutes)
            params, _ = shard_batch(params, size)
            state, _ = shard_batch(state, size)
            state, _, _ = run(scene, params, state, lead, chunk=s.sample_every, ensemble=True)  # the ramp's program
            start = np.asarray([c.config.theta for c in chutes])
            self.members[g] = [dataclasses.replace(c, state=jax.tree.map(lambda a, j=j: a[j], state),
                                                   flow_time=c.flow_time + lead * dt) for j, c in enumerate(chutes)]
            n_mobile = int(np.sum(~np.asarray(chutes[0].state.frozen)))
            thetas, velocities = [start], [np.asarray(jax.vmap(mean_vx)(state))[:size]]
            for k in range(1, n_ramp + 1):
                at = start - k * step_deg
                batch = np.concatenate([at, np.repeat(at[-1:], len(params.dt) - size)])
                state, _, _ = run(scene, with_parameters(params, {THETA: jnp.asarray(batch)}), state,
                                  s.sample_every, ensemble=True)
                thetas.append(at)
                velocities.append(np.asarray(jax.vmap(mean_vx)(state))[:size])
                if np.all(np.min(np.stack(velocities), axis=0) < STOP_VELOCITY):
                    break
            particle_steps += n_mobile * size * (lead + (len(thetas) - 1) * s.sample_every)
            thetas, velocities = np.stack(thetas), np.stack(velocities)
            for j in range(size):
                r = self.row_of[g][j]
                angle, why = stop_angle(thetas[:, j], velocities[:, j])
                angles[r].append(angle)
                if why:
                    stopped[r] = False
                    reasons[r] = reasons[r] or f"seed {s.seeds[j // len(self.angles[g])]}: {why}"
        self.evaluations += 1
        k = len(s.seeds)
        theta = np.asarray([np.mean(a) for a in angles])
        spread = np.asarray([np.std(a, ddof=1) if k > 1 else 0.0 for a in angles])
        sem = np.maximum(spread / np.sqrt(k), step_deg)
        return theta, sem, stopped, tuple(reasons), int(particle_steps), [list(map(float, a)) for a in angles]
