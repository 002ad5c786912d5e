"""The run file of `jaxdem calibrate flow-rule` (HDF5), rewritten whole after every
iteration: written to `<path>.partial` and renamed over `<path>`, so an interruption at any
point leaves the last complete iteration's file (the fit loses at most the iteration in
flight).

    /                attrs: job ("calibrate flow-rule"), format (int), settings (JSON: the
                     fit's options: fit (the fitted names), start (name -> value), bounds,
                     probe, max_step (name -> value; format 2: one for all), memory,
                     max_iterations, float64, restitution_wall (format 4; earlier
                     formats: impacts of two spheres)), setup (JSON of `chutes.ChuteSetup`), targets
                     (JSON: theta_deg, h, mean_vx, sigma, source), restitution (JSON of the
                     impact table, when gamma_n is fitted), evaluations (JSON list: one
                     `chutes.Evaluation.to_dict` per iteration, with its exact rows), and
                     summary (JSON of the --json object) once the fit has ended.
    /members         the members' scenes, params, configs and states per height group
                     (`chutes.ChuteModel.write`): the warm start of the next iteration.
    /stops           the same for the h_stop rows' piles (`stops.StopModel`), when the
                     targets have h_stop rows: their states at the top of the ramp.
"""
from __future__ import annotations

import json
import os

import h5py
import numpy as np

JOB = "calibrate flow-rule"
# 4: impacts on a wall (settings' restitution_wall); 3: per-coefficient probe, max_step, bounds and
# impact rows; 2: one of each for all; 1: mu alone
FORMAT = 4
READS = (2, 3, 4)


def write(path, settings: dict, setup, targets, model, evaluations, summary=None, restitution=None):
    from .restitution_rows import targets_to_dict as restitution_to_dict
    tmp = path + ".partial"
    with h5py.File(tmp, "w") as f:
        f.attrs.update(job=JOB, format=FORMAT, settings=json.dumps(settings), setup=setup.to_json(),
                       targets=json.dumps(targets_to_dict(targets)),
                       evaluations=json.dumps([e.to_dict() for e in evaluations]))
        if restitution is not None:
            f.attrs["restitution"] = json.dumps(restitution_to_dict(restitution))
        if summary is not None:
            f.attrs["summary"] = json.dumps(summary)
        model.write(f)
    os.replace(tmp, path)


def targets_to_dict(t) -> dict:
    sigma = None if t.sigma is None else [None if np.isnan(x) else float(x) for x in t.sigma]
    stops = lambda a: None if a is None else a.tolist()
    return dict(theta_deg=t.theta_deg.tolist(), h=t.h.tolist(), mean_vx=t.mean_vx.tolist(), sigma=sigma,
                stop_theta_deg=stops(t.stop_theta_deg), stop_h=stops(t.stop_h), source=t.source,
                lines=list(t.lines) if t.lines else None)


def targets_from_dict(d):
    from .targets import FlowRuleTargets
    sigma = None if d["sigma"] is None else [np.nan if x is None else x for x in d["sigma"]]
    return FlowRuleTargets(d["theta_deg"], d["h"], d["mean_vx"], sigma, d.get("stop_theta_deg"), d.get("stop_h"),
                           source=d["source"], lines=tuple(d["lines"]) if d["lines"] else None)


def check(path, option="--resume"):
    """Refuses, in one line naming the option, what is not a flow-rule fit's run file."""
    if not os.path.exists(path):
        raise ValueError(f"{option} {path}: no such file")
    if not os.path.isfile(path) or not h5py.is_hdf5(path):
        raise ValueError(f"{option} {path}: not an HDF5 file")
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            f.visititems(lambda _, obj: obj[()] if isinstance(obj, h5py.Dataset) else None)  # every dataset reads
    except OSError as err:
        raise ValueError(f"{option} {path}: truncated or corrupt HDF5 file ({err})") from None
    if attrs.get("job") != JOB:
        raise ValueError(f"{option} {path}: not a run file of jaxdem {JOB} (job {attrs.get('job')!r})")
    if int(attrs.get("format", 0)) not in READS:
        raise ValueError(f"{option} {path}: run file format {attrs.get('format')}, this version reads "
                         f"{' and '.join(map(str, READS))} (start the fit again)")


def member_count(h, n_seeds: int, stop_h=None) -> int:
    """The largest height group's member count (seeds x its rows; the flow rows' and the
    h_stop rows' groups), from the rows' h alone (no jax: the device split comes before
    jax's first computation)."""
    groups = [list(h)] + ([list(stop_h)] if stop_h is not None else [])
    return max(g.count(x) for g in groups for x in g) * n_seeds


def stored_member_count(path) -> int:
    """`member_count` of a fit's run file (checked by `check` first)."""
    check(path)
    with h5py.File(path, "r") as f:
        targets = json.loads(f.attrs["targets"])
        return member_count(targets["h"], len(json.loads(f.attrs["setup"])["seeds"]), targets.get("stop_h"))


def read(path):
    """(settings, setup, targets, restitution targets or None, evaluations, summary or
    None, and a function that reads the model back, to be called once jax's precision
    is set)."""
    from .chutes import ChuteModel, Evaluation
    from .restitution_rows import targets_from_dict as restitution_from_dict
    from .setup import ChuteSetup
    check(path)
    with h5py.File(path, "r") as f:
        settings = json.loads(f.attrs["settings"])
        settings.setdefault("restitution_wall", False)  # formats 2, 3: impacts of two spheres
        setup = ChuteSetup.from_json(f.attrs["setup"])
        targets = targets_from_dict(json.loads(f.attrs["targets"]))
        restitution = restitution_from_dict(json.loads(f.attrs["restitution"])) if "restitution" in f.attrs else None
        evaluations = [Evaluation.from_dict(d) for d in json.loads(f.attrs["evaluations"])]
        summary = json.loads(f.attrs["summary"]) if "summary" in f.attrs else None

    def model():
        with h5py.File(path, "r") as f:
            return ChuteModel.read(f, targets, setup)
    return settings, setup, targets, restitution, evaluations, summary, model
