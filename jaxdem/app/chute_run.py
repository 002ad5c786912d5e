"""Running a chute and reporting it: the measured run (`run_chute`), its run file
(`run_meta`, checkpoints, `resume_chute`) and its summary (`summarize`, `summary_of`:
the `jaxdem chute --json` keys).

`run_chute` keeps four concerns apart: the batch it steps (`_Batch`: one chute, or an
ensemble over tilt angles and seeds), what it measures (`_Recorder`: the bulk series,
profile sums over the averaging window, its blocks and the slab mass and momentum at
the block boundaries), what it writes (`_persist`: series, profile windows,
snapshots, the restart checkpoint) and what it reports (`summarize` per member).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import analysis as A
from .. import io
from ..backend import shard_batch
from ..engine.rollout import ObserveWithParams, run
from ..io import jsonable
from ..scenes.chute import Chute, ChuteConfig, ensemble, ensemble_members, tilt


@dataclasses.dataclass
class _Batch:
    """What a chute run steps: scene, params and state (batched and sharded over the
    devices for an ensemble), its members [(seed, theta)] and their chutes (None and
    [chute] for one system)."""

    scene: object
    params: object
    state: object
    members: Optional[list]
    chutes: list

    @property
    def batched(self) -> bool:
        return self.members is not None

    @property
    def size(self) -> int:
        return len(self.members) if self.batched else 1

    def real(self, s):
        """A state without the shard padding."""
        return jax.tree.map(lambda a: a[:self.size], s) if self.batched else s


def _batch(chute: Chute, thetas, seeds, resume) -> _Batch:
    if thetas is None and seeds is None and (resume or {}).get("batch") is None:
        return _Batch(chute.scene, chute.params, chute.state, None, [chute])
    if resume is not None:  # a sweep's checkpoint
        scene, (params, state, members) = chute.scene, resume["batch"]
        chutes = [chute] * len(members)  # the file's settling and flow time
    else:
        scene, params, state, members = ensemble([chute] + list(seeds or []), thetas)
        chutes = ensemble_members([chute] + list(seeds or []), thetas)
    params, _ = shard_batch(params, len(members))
    state, _ = shard_batch(state, len(members))
    _check_shared_material(params)
    return _Batch(scene, params, state, members, chutes)


class _Recorder:
    """A chute run's measurements, accumulated on the host chunk by chunk (sample k =
    the k-th chunk of `sample_every` steps): the series rows, the profile sums of the
    averaging window (samples after `first`), of each of its blocks and of the current
    profile window, and the slab mass and x momentum at the block boundaries."""

    def __init__(self, batch: _Batch, z_base, dz, n_bins, n_samples, first):
        self.batch, self.z_base, self.dz, self.n_bins, self.first = batch, z_base, dz, n_bins, first
        self.bounds = A.block_bounds(first, n_samples)
        self.blocks = [None] * (len(self.bounds) - 1)
        shape = (batch.size, len(self.bounds), 2, n_bins) if batch.batched else (len(self.bounds), 2, n_bins)
        self.edges = np.full(shape, np.nan)
        self.series, self.acc, self.window_acc = [], None, None

    def edge_of(self, s):
        return A.slab_mass_momentum(self.batch.real(s), self.z_base, self.dz, self.n_bins)

    def add(self, k, row, sums, s):
        """Sample k's series row and profile sums (summed over the chunk), state s at its end."""
        self.series.append(row)
        if k > self.first:
            self.acc = A.add_sums(self.acc, sums)
            b = int(np.searchsorted(self.bounds, k - 1, side="right")) - 1  # the block of sample k - 1
            self.blocks[b] = A.add_sums(self.blocks[b], sums)
        if k in self.bounds:
            self.edges[..., int(np.searchsorted(self.bounds, k)), :, :] = self.edge_of(s)
        self.window_acc = A.add_sums(self.window_acc, sums)

    def extra(self) -> dict:
        """The accumulators as the checkpoint's extra arrays."""
        return {**_flatten(self.acc, "acc"), **_flatten(self.window_acc, "window"),
                **{k: v for b, su in enumerate(self.blocks) for k, v in _flatten(su, f"block{b}").items()},
                "edges/mass": self.edges[..., 0, :], "edges/momentum_x": self.edges[..., 1, :]}

    def restore(self, old_series, extra, n_rows):
        """Continues from a checkpoint: its first n_rows series rows and accumulators."""
        self.series = [{key: old_series[key][r] for key in old_series} for r in range(n_rows)]
        self.acc, self.window_acc = (_unflatten(extra, name) for name in ("acc", "window"))
        self.blocks = [_unflatten(extra, f"block{b}") for b in range(len(self.blocks))]
        if "edges/mass" in extra:  # (absent in files of older versions: no steady verdict then)
            self.edges = np.stack([extra["edges/mass"], extra["edges/momentum_x"]], axis=-2)


@functools.lru_cache(maxsize=8)
def _slab_observer(scene, z_base, dz, n_bins):
    """The chunk's observation (`analysis.slab_sums` with each member's own params), one
    object per (scene, slabs), so that another run of the same scene at any material and
    tilt reuses the compiled chunk instead of tracing and compiling it anew."""
    return ObserveWithParams(lambda params, s: A.slab_sums(scene, params, s, z_base, dz, n_bins))


def _profiles(sums, n, z_base, dz, area, batch: _Batch):
    """Averaged profiles of summed slab sums over n profile samples (per member for an ensemble)."""
    prof = lambda su: A.profiles(su, n, z_base, dz, area)
    if not batch.batched:
        return prof(sums)
    per = [prof(jax.tree.map(lambda a, b=b: a[b], sums)) for b in range(batch.size)]
    return {key: per[0][key] if key == "z" else np.stack([p[key] for p in per]) for key in per[0]}


def _persist(writer, rec: _Recorder, row, s, done, k, window, window_profiles, snapshot_every, dt):
    """Writes a chunk's results: the series row, the profile window when one is complete,
    a snapshot (single systems) and the restart checkpoint with the accumulators."""
    writer.append_series({key: np.asarray(v)[None] for key, v in row.items()})
    if k % window == 0:
        writer.append_profiles(window_profiles())
    if not rec.batch.batched and snapshot_every and done % snapshot_every == 0:  # snapshots are per system
        writer.write_snapshot(s, done * dt)
    writer.write_checkpoint(rec.batch.real(s), extra=rec.extra())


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
    averaging window); the regime is `analysis.steady_flow` on the mean-velocity series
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
    batch = _batch(chute, thetas, seeds, resume)
    observe = _slab_observer(batch.scene, float(chute.z_base), float(dz), n_bins)
    series_fn = jax.vmap(lambda s: A.bulk_series(s, area)) if batch.batched else (lambda s: A.bulk_series(s, area))
    per_sample = sample_every // profile_every
    n_samples = n_steps // sample_every
    rec = _Recorder(batch, chute.z_base, dz, n_bins, n_samples, int(np.floor(n_samples * (1.0 - average_last))))
    start = 0
    if resume is not None:
        start = int(chute.state.step)
        if start % sample_every or start > n_steps:
            raise ValueError(f"checkpoint step {start} is not a sample boundary of {sample_every} within {n_steps}")
        rec.restore(resume["series"], resume["extra"], start // sample_every)
    elif rec.first == 0:
        rec.edges[..., 0, :, :] = rec.edge_of(batch.state)
    window = window or max(n_samples // 5, 1)
    n_mobile = int(np.sum(~np.asarray(chute.state.frozen)))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_steps, initial=start, unit="step", dynamic_ncols=True)
    timing = dict(t0=None, steps=0)
    dt = float(np.asarray(batch.params.dt).reshape(-1)[0])
    profiles_of = lambda sums, n: _profiles(sums, n, chute.z_base, dz, area, batch)

    def on_chunk(done, s, obs):
        done += start
        if timing["t0"] is None:  # the first chunk includes compilation
            timing["t0"] = time.perf_counter()
        else:
            timing["steps"] += sample_every
        k = done // sample_every
        row = {key: np.asarray(v) for key, v in series_fn(s).items()}
        row["time"] = np.asarray(done * dt)
        rec.add(k, row, jax.tree.map(lambda a: jnp.sum(a, axis=0), obs), s)  # obs: the chunk's profile samples
        if writer is not None:
            _persist(writer, rec, row, s, done, k, window, lambda: profiles_of(rec.window_acc, window * per_sample),
                     snapshot_every, dt)
        if k % window == 0:
            rec.window_acc = None
        if bar is not None:
            el = time.perf_counter() - timing["t0"]
            rate = n_mobile * timing["steps"] * batch.size / el if el > 0 else float("nan")
            bar.set_postfix_str(f"t={done * dt:.2f} tau, "
                                + (f"{rate:.3g} particle-steps/s" if timing["steps"] else "first chunk, compiling"))
            bar.update(sample_every)

    try:
        final, _, regrowths = run(batch.scene, batch.params, batch.state, n_samples * sample_every - start,
                                  chunk=sample_every, ensemble=batch.batched, progress=on_chunk, observe=observe,
                                  observe_every=profile_every, keep_observations=False)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - timing["t0"] if timing["t0"] is not None else float("nan")
    rate = n_mobile * timing["steps"] * batch.size / elapsed if timing["steps"] else float("nan")
    out = dict(series={key: np.stack([s[key] for s in rec.series]) for key in rec.series[0]},
               state=final, regrowths=regrowths, particle_steps_per_s=rate, n_mobile=n_mobile, dz=dz,
               window=window, sample_every=sample_every)
    out.update(_report(rec, out["series"], profiles_of, per_sample, window, n_samples, sample_every, dt))
    return out


def _report(rec: _Recorder, ser, profiles_of, per_sample, window, n_samples, sample_every, dt) -> dict:
    """The averaged profiles and, per member, the `summarize` scalars and settled."""
    batch = rec.batch
    prof = profiles_of(rec.acc, (n_samples - rec.first) * per_sample)
    block_prof = [None if su is None else profiles_of(su, (b1 - b0) * per_sample)
                  for su, b0, b1 in zip(rec.blocks, rec.bounds[:-1], rec.bounds[1:])]
    evidence = dict(time=ser["time"], first=rec.first, edge_times=rec.bounds * sample_every * dt, dt=dt)
    if not batch.batched:
        chute = batch.chutes[0]
        return dict(profiles=prof, **summarize(prof, ser["mean_vx"], window, chute.config.theta,
                                               flow_time=chute.flow_time, block_profiles=block_prof,
                                               edges=rec.edges, **evidence), settled=chute.settled)
    member = lambda d, b: None if d is None else {k: v if k == "z" else v[b] for k, v in d.items()}
    per = [summarize(member(prof, b), ser["mean_vx"][:, b], window, t, flow_time=batch.chutes[b].flow_time,
                     block_profiles=[member(p, b) for p in block_prof], edges=rec.edges[b], **evidence)
           for b, (_, t) in enumerate(batch.members)]
    return dict(profiles=prof, **{key: [p[key] for p in per] for key in per[0]}, members=batch.members,
                settled=[c.settled for c in batch.chutes])


def _check_shared_material(params):
    """The profile sums of an ensemble use one material: members may differ in gravity only."""
    rest = params.replace(gravity=jnp.zeros_like(params.gravity))
    if not all(bool(np.all(np.asarray(a) == np.asarray(a)[:1])) for a in jax.tree.leaves(rest)):
        raise ValueError("run_chute ensembles must share the material parameters (members may differ in theta only)")


def summarize(prof, mean_vx, window, theta, *, time, first, flow_time=0.0, block_profiles=(), edges=None,
              edge_times=None, dt=None):
    """Run scalars from averaged profiles and the mean-velocity series: mean_vx (last
    window) and mean_vx_sem (its standard error, `analysis.correlated_mean_error` over
    the window's samples; NaN when not estimable), regime and regime_reason
    (`analysis.steady_flow`), h (free surface above the base, phi at half maximum),
    phi_bulk and stress_ratio (bulk slabs: 3 d from base and surface; NaN if the pile is
    thinner), inertia (the x-momentum change of the grains above the bulk planes over
    their weight, the term that completes the momentum balance -sigma_xz/sigma_zz =
    tan(theta) - inertia; NaN without bulk slabs), bagnold_A and bagnold_r2 (fit over the
    pile), theta, flow_time (tau of flow at the end of the run).

    Args:
      time, first: the series' times (tau) and the averaging window's first sample.
      block_profiles, edges, edge_times: the window's blocks (`analysis.block_bounds`):
        averaged profiles per block, `analysis.slab_mass_momentum` at the block
        boundaries (n_blocks + 1, 2, n_bins) and their times (tau).
    """
    _, surface = A.pile_extent(prof)
    bulk = A.bulk_slice(prof, 0.0, surface)
    inside = (prof["z"] > 0) & (prof["z"] < surface)
    try:
        a, r2 = A.bagnold_fit(prof["z"][inside], prof["vx"][inside], surface)
    except ValueError:
        a, r2 = float("nan"), float("nan")
    w = A.window_means(mean_vx, window)
    last = np.asarray(mean_vx, float)[(len(w) - 1) * window:len(w) * window] if len(w) else np.asarray(mean_vx, float)
    ratio_of = lambda p: float(-np.sum(p["sigma_xz"][bulk]) / np.sum(p["sigma_zz"][bulk])) if bulk.any() else np.nan
    ratio = ratio_of(prof)
    inertia = ratio_blocks = inertia_blocks = None
    if bulk.any() and edges is not None and np.all(np.isfinite(edges)) and all(p is not None for p in block_profiles):
        inertia = A.inertia_above(edges[[0, -1]], edge_times[[0, -1]], bulk, theta)  # planes: bulk slabs' lower edges
        inertia_blocks = [A.inertia_above(edges[j:j + 2], edge_times[j:j + 2], bulk, theta)
                          for j in range(len(block_profiles))]
        ratio_blocks = [ratio_of(p) for p in block_profiles]
    regime = A.steady_flow(time, mean_vx, first, h=surface, theta=theta, flow_time=flow_time, ratio=ratio,
                           ratio_blocks=ratio_blocks, inertia=inertia, inertia_blocks=inertia_blocks,
                           window=window, dt=dt)
    return dict(mean_vx=float(w[-1]) if len(w) else float(np.mean(mean_vx)),
                mean_vx_sem=A.correlated_mean_error(last), regime=regime.regime,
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


SUMMARY_KEYS = ("mean_vx", "mean_vx_sem", "regime", "regime_reason", "phi_bulk", "bagnold_A", "bagnold_r2",
                "stress_ratio", "inertia", "h", "theta", "flow_time", "settled")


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
    return jsonable(out)
