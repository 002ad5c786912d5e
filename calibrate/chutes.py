"""The forward model of a flow-rule fit: steady chute flows at the targets' (theta, h),
one compiled ensemble per height (every seed's pile at each of that height's angles),
warm-started from the previous evaluation's states.

An evaluation at a point (the fitted coefficients: mu, mu_roll) sets them in every
member and runs `relax_steps` (the first
evaluation: `develop_steps`, the flow developing from the settled pile) and then
`average_steps` with `jaxdem.run_chute`; each member's V is the mean of its mean x
velocity samples over the last `average_steps`, sem_i that mean's error
(`analysis.correlated_mean_error`), and its regime `jaxdem.analysis.steady_flow`'s verdict
(on the run's averaging window, the same last `average_steps`); a member not steady then
runs up to `max_extensions` further windows of `average_steps` and is measured on its
last (the ones before count as relaxation). A target's
prediction is the mean over its seeds' members, with the standard error

    sem = sqrt(max(s^2, mean(sem_i^2)) / n_seeds),

s the spread of the seeds' V (ddof 1) and sem_i each member's own error over its window
(with one seed sem = sem_1): independent piles differ by more than one
run's noise (a 10 x 5 d box: +-25% seed to seed, README). It is steady only when every
member is. The flow time before an evaluation counts towards the steady verdict's
duration test; its drift test over the window is what sees a flow still relaxing to the
new mu.

With h_stop rows (`stops.StopModel`, `ChuteModel.stops`) an evaluation also measures each
row's stop angle; the evaluation's arrays then hold the flow rows first and the h_stop
rows after them.
"""
from __future__ import annotations

import dataclasses
import json
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxdem import io
from jaxdem.analysis.statistics import correlated_mean_error
from jaxdem.app.chute_run import run_chute
from jaxdem.scenes import chute as CH

from .flow_gradients import with_parameters
from .setup import ChuteSetup


def show_point(point: dict) -> str:
    """A point (name -> value) as progress lines and messages print it."""
    return ", ".join(f"{k} = {v:.6g}" for k, v in point.items())


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """The predictions at one point (name -> value of the fitted coefficients): per target
    mean_vx (d/tau; for an h_stop row after the flow rows: its stop angle, degrees), sem,
    steady (an h_stop row: every layer stopped within its ramp) and the first failing
    member's reason ('' when none); the simulated particle-steps (mobile grains x steps, all members),
    simulated tau of the longest-run member, wall time (s); `exact`: None, or the exact rows at the point
    (`restitution_rows.RestitutionRows`: residuals, jacobian, separated, predicted);
    `per_seed`: None, or (n_seeds, n_rows) each seed's own value per row (its members'
    V, an h_stop row's stop angle), whose mean is mean_vx: the piles of one seed share
    its base at every row, so their deviations are correlated across rows (`secant`)."""

    point: dict
    mean_vx: np.ndarray
    sem: np.ndarray
    steady: np.ndarray
    reasons: tuple
    particle_steps: int
    simulations: int
    tau: float
    wall_time: float
    exact: Optional[dict] = None
    per_seed: Optional[np.ndarray] = None

    def to_dict(self) -> dict:
        return dict(point=dict(self.point), mean_vx=self.mean_vx.tolist(), sem=self.sem.tolist(),
                    steady=self.steady.tolist(), reasons=list(self.reasons), particle_steps=self.particle_steps,
                    simulations=self.simulations, tau=self.tau, wall_time=self.wall_time, exact=self.exact,
                    per_seed=None if self.per_seed is None else np.asarray(self.per_seed).tolist())

    @classmethod
    def from_dict(cls, d) -> "Evaluation":
        return cls({k: float(v) for k, v in d["point"].items()}, np.asarray(d["mean_vx"], float),
                   np.asarray(d["sem"], float), np.asarray(d["steady"], bool), tuple(d["reasons"]),
                   int(d["particle_steps"]), int(d["simulations"]), float(d["tau"]), float(d["wall_time"]),
                   d.get("exact"), None if d.get("per_seed") is None else np.asarray(d["per_seed"], float))


class ChuteModel:
    """Steady chute flows at the targets' (theta_deg, h) rows for given contact coefficients.

    Build it with `ChuteModel.build(targets, setup, start)` (settles one pile per height and
    seed: the cold start) or from a fit's run file (`read`). `members[g]` are the
    `Chute`s of height group g, seed-major over `angles[g]`; `row_of[g][j]` the target
    row member j answers."""

    def __init__(self, targets, setup: ChuteSetup, heights, angles, members, settle_particle_steps: int):
        self.targets, self.setup = targets, setup
        self.heights, self.angles, self.members = list(heights), [list(a) for a in angles], list(members)
        self.settle_particle_steps = int(settle_particle_steps)
        self.evaluations = 0
        self.stops = None
        self.row_of = []
        thetas, hs = self.rows(targets)
        for h, angles_h in zip(self.heights, self.angles):
            rows = {(t, hh): r for r, (t, hh) in enumerate(zip(thetas, hs))}
            self.row_of.append([rows[(t, h)] for _ in setup.seeds for t in angles_h])

    @staticmethod
    def rows(targets):
        """(theta_deg, h) of the rows this model answers: the flow rows."""
        return targets.theta_deg.tolist(), targets.h.tolist()

    @classmethod
    def groups(cls, targets):
        """(heights, angles per height) of the rows, in the order of first appearance."""
        thetas, hs = cls.rows(targets)
        heights = list(dict.fromkeys(hs))
        return heights, [[t for t, hh in zip(thetas, hs) if hh == h] for h in heights]

    @classmethod
    def build(cls, targets, setup: ChuteSetup, start: dict, progress=None) -> "ChuteModel":
        """Settles the piles with the material of `setup` at the point `start` (name ->
        value: the fitted coefficients), each tilted to its row's angle (`start_angle`),
        and those of the h_stop rows (`stops.StopModel`) when the targets have any."""
        heights, angles = cls.groups(targets)
        material = setup.material_at(start)
        members, settle = [], 0
        for h, angles_h in zip(heights, angles):
            piles = []
            for seed in setup.seeds:
                if progress is not None:
                    progress(f"building the pile h = {h:g} d, seed {seed}{cls.LABEL}")
                config = CH.ChuteConfig(theta=cls.start_angle(setup, angles_h[0]), height=h, lx=setup.lx,
                                        ly=setup.ly, base=setup.base, polydispersity=setup.polydispersity, seed=seed,
                                        base_seed=setup.base_seed)
                pile = CH.build(config, **material, settle_steps=setup.settle_steps)
                settle += pile.settle_steps * int(np.asarray(pile.state.position).shape[0])
                piles.append(pile)
            members.append([CH.tilt(p, cls.start_angle(setup, t)) for p in piles for t in angles_h])
        model = cls(targets, setup, heights, angles, members, settle)
        if cls is ChuteModel and targets.stop_h is not None:
            from .stops import StopModel
            model.stops = StopModel.build(targets, setup, start, progress)
        return model

    LABEL = ""  # (progress messages)

    @staticmethod
    def start_angle(setup, theta):
        """The angle a member of a row at `theta` is built and warm-started at: the row's."""
        return theta

    @property
    def n_simulations(self) -> int:
        return sum(len(m) for m in self.members) + (0 if self.stops is None else self.stops.n_simulations)

    @property
    def total_settle_particle_steps(self) -> int:
        return self.settle_particle_steps + (0 if self.stops is None else self.stops.settle_particle_steps)

    def evaluate(self, point: dict, progress=None) -> Evaluation:
        """Runs every member at the point (name -> value) from its current state (the warm start) and
        measures; the members keep their final states for the next evaluation. A member whose
        flow is not steady runs up to `setup.max_extensions` further windows of
        `average_steps` (the window before counted as relaxation), measured on the last."""
        s = self.setup
        lead = s.develop_steps if self.evaluations == 0 else s.relax_steps
        n = self.targets.n_rows
        values = [[] for _ in range(n)]
        errors = [[] for _ in range(n)]
        reasons = [""] * n
        steady = np.ones(n, bool)
        particle_steps, longest, t0 = 0, 0, time.perf_counter()
        for g, chutes in enumerate(self.members):
            chutes = [dataclasses.replace(c, params=with_parameters(c.params, point)) for c in chutes]
            todo = list(range(len(chutes)))
            n_steps, windows = lead + s.average_steps, {}
            for extension in range(s.max_extensions + 1):
                if progress is not None:
                    progress(f"{show_point(point)}: h = {self.heights[g]:g} d, {len(todo)} members, {n_steps} steps"
                             + (f" (extension {extension}: not steady)" if extension else ""))
                runs, n_mobile = self._run([chutes[j] for j in todo], n_steps)
                for j, (window, regime, reason, state) in zip(todo, runs):
                    windows[j] = window, regime, reason
                    c = chutes[j]
                    chutes[j] = dataclasses.replace(c, state=state.replace(step=jnp.zeros_like(state.step)),
                                                    flow_time=c.flow_time + n_steps * float(np.asarray(c.params.dt)))
                particle_steps += n_mobile * n_steps * len(todo)
                todo = [j for j in todo if windows[j][1] != "steady"]
                n_steps = s.average_steps
                if not todo:
                    break
            for j in range(len(chutes)):
                r = self.row_of[g][j]
                window, regime, reason = windows[j]
                values[r].append(float(np.mean(window)))
                errors[r].append(correlated_mean_error(window))
                if regime != "steady":
                    steady[r] = False
                    reasons[r] = reasons[r] or f"seed {s.seeds[j // len(self.angles[g])]}: {regime} ({reason})"
            self.members[g] = chutes
            longest = max(longest, lead + (extension + 1) * s.average_steps)  # (the last round run)
        self.evaluations += 1
        v = np.asarray([np.mean(x) for x in values])
        k = len(s.seeds)
        within = np.asarray([np.mean(np.square(e)) for e in errors])
        spread = np.asarray([np.var(x, ddof=1) if k > 1 else 0.0 for x in values])
        sem = np.sqrt(np.maximum(spread, within) / k)
        ev = Evaluation({k: float(x) for k, x in point.items()}, v, sem, steady, tuple(reasons), int(particle_steps),
                        self.n_simulations,
                        longest * float(np.asarray(self.members[0][0].params.dt)), time.perf_counter() - t0,
                        per_seed=np.asarray(values, float).T)  # (a row's members are in seed order)
        return ev if self.stops is None else self.stops.extend(ev, point, progress)

    def _run(self, chutes, n_steps):
        """`run_chute` of `chutes` (one ensemble) for `n_steps`: per member its averaging
        window of mean x velocity samples (the last `average_steps`), regime, regime
        reason and final state; and the mobile grains per member."""
        s = self.setup
        res = run_chute(chutes[0], n_steps, sample_every=s.sample_every, seeds=chutes[1:] or None,
                        average_last=s.average_steps / n_steps)
        series = np.asarray(res["series"]["mean_vx"]).reshape(n_steps // s.sample_every, -1)
        window = series[-(s.average_steps // s.sample_every):]
        if len(chutes) == 1:  # one member: run_chute's scalars
            res = {k: [res[k]] for k in ("regime", "regime_reason")} | \
                  dict(state=jax.tree.map(lambda a: a[None], res["state"]), n_mobile=res["n_mobile"])
        return [(window[:, j], res["regime"][j], res["regime_reason"][j],
                 jax.tree.map(lambda a, j=j: a[j], res["state"])) for j in range(len(chutes))], res["n_mobile"]

    # ------------------------------------------------------------ the run file's part
    GROUP = "members"  # the run file's group

    def write(self, f):
        """Writes the members (scene, params, configs, z_base, flow times and states of
        each height group) under /members (h_stop rows' under /stops) of an open HDF5 file."""
        if self.stops is not None:
            self.stops.write(f)
        root = f.create_group(self.GROUP)
        root.attrs.update(heights=json.dumps(self.heights), angles=json.dumps(self.angles),
                          settle_particle_steps=self.settle_particle_steps, evaluations=self.evaluations)
        for g, chutes in enumerate(self.members):
            grp = root.create_group(f"group{g}")
            grp.attrs.update(scene=io.scene_to_json(chutes[0].scene),
                             params=json.dumps([io.params_to_json(c.params) for c in chutes]),
                             configs=json.dumps([dataclasses.asdict(c.config) for c in chutes]),
                             z_base=json.dumps([float(c.z_base) for c in chutes]),
                             flow_time=json.dumps([float(c.flow_time) for c in chutes]),
                             settled=json.dumps([bool(c.settled) for c in chutes]),
                             settle_steps=json.dumps([int(c.settle_steps) for c in chutes]))
            for j, c in enumerate(chutes):  # one by one: the piles' lists differ in capacity
                io.write_state(grp.create_group(f"state{j}"), c.state)

    @classmethod
    def read(cls, f, targets, setup: ChuteSetup) -> "ChuteModel":
        """The model `write` stored under /members (/stops) of an open HDF5 file, bit for bit."""
        root = f[cls.GROUP]
        members = []
        for g in range(len(json.loads(root.attrs["heights"]))):
            grp = root[f"group{g}"]
            scene = io.scene_from_json(grp.attrs["scene"])
            items = zip(json.loads(grp.attrs["params"]), json.loads(grp.attrs["configs"]),
                        json.loads(grp.attrs["z_base"]), json.loads(grp.attrs["flow_time"]),
                        json.loads(grp.attrs["settled"]), json.loads(grp.attrs["settle_steps"]))
            members.append([CH.Chute(CH.ChuteConfig(**config), scene, io.params_from_json(params),
                                     io.read_state(grp[f"state{j}"], scene), z, steps, settled, flow)
                            for j, (params, config, z, flow, settled, steps) in enumerate(items)])
        model = cls(targets, setup, json.loads(root.attrs["heights"]), json.loads(root.attrs["angles"]), members,
                    int(root.attrs["settle_particle_steps"]))
        model.evaluations = int(root.attrs["evaluations"])
        if cls is ChuteModel and "stops" in f:
            from .stops import StopModel
            model.stops = StopModel.read(f, targets, setup)
        return model
