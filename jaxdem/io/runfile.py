"""Run files (HDF5) and bit-exact restarts.

HDF5 run file schema (units in d, m, tau = sqrt(d/g), mg; every dataset has a `units`
attribute, "1" for dimensionless and index data):

    /                      attrs: jaxdem_version (str), scene (JSON of `Scene`, walls
                           included), params (JSON: {"dtype": ..., "leaves": {"normal.k_n":
                           2e5, "gravity": [0, 0, -1], ...}}), and the caller's `meta`
                           items (e.g. theta, height, seed), one attribute each.
    /series/<key>          (n_rows, ...) appendable (maxshape (None, ...)); all keys of a
                           group share n_rows. attrs: length (committed rows).
    /profiles/z            (B,) bin centres, d, written once.
    /profiles/<key>        (n_windows, ...) appendable, one row per time-averaged
                           window (e.g. phi, vx (B,)). attrs: length (committed windows).
    /snapshots/<step:09d>  position (N, 3), velocity (N, 3), angular_velocity (N, 3) if
                           rotating, radius (N,), mass (N,), frozen (N,) bool.
                           attrs: step, time (tau).
    /final                 the finished run's averaged profiles (name -> (B,), or
                           (members, B) for a sweep); attrs: summary (JSON of the
                           run's scalars, the CLI's --json keys).
    /checkpoint            every non-None `State` leaf (position, velocity, ...,
                           force_prev, torque_prev, history, wall_history, step) and
                           neighbor/{idx (N, K), reference_position (N, 3), error_code}
                           with neighbor attrs max_occupancy and cell_list_capacity (absent
                           for all-pairs lists). attrs: step, and batch (members) for a
                           sweep, whose arrays then carry a leading member axis.
                           Replaced at each write.

Interruption: every write ends with a flush. Appends commit their new `length` only
after all datasets of the group are written, and snapshots and checkpoints are written
to `<name>.partial` and renamed when complete, so a KeyboardInterrupt (or any
exception) at any point leaves every earlier chunk readable (`RunFile.__exit__` closes
the file). A SIGKILL between writes loses nothing that was flushed; a SIGKILL during a
write loses that write at worst, provided HDF5's own metadata survives (HDF5 gives no
crash-consistency guarantee outside SWMR mode, which cannot create groups).
"""
from __future__ import annotations

import dataclasses
import json
from typing import Optional

import h5py
import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition

from .. import __version__
from ..engine import neighbors as nb
from ..params import GROUPS, NormalParams, Params, TangentialParams
from ..scene import Scene
from ..state import State
from ..walls import wall_from_dict, wall_to_dict

UNITS = {  # default `units` attribute by dataset name
    "time": "tau", "step": "1", "position": "d", "position_residual": "d", "velocity": "d/tau",
    "angular_velocity": "rad/tau",
    "force": "mg", "torque": "mgd", "force_prev": "mg", "torque_prev": "mgd", "history": "d",
    "wall_history": "d", "radius": "d", "mass": "m", "frozen": "1", "idx": "1", "reference_position": "d",
    "error_code": "1", "z": "d", "phi": "1", "vx": "d/tau", "vy": "d/tau", "vz": "d/tau",
    "mean_vx": "d/tau", "kinetic_energy": "mgd", "flow_rate": "d^2/tau", "temperature": "gd",
    "sigma_xx": "mg/d^2", "sigma_yy": "mg/d^2", "sigma_zz": "mg/d^2", "sigma_xz": "mg/d^2", "stress_ratio": "1",
    "count": "1", "volume": "d^3", "momentum": "m d/tau", "momentum2": "m d^2/tau^2", "sigma_contact": "mgd",
    "momentum_x": "m d/tau",
}
_RESERVED = ("jaxdem_version", "scene", "params")


def _units(name: str, units: Optional[dict]) -> str:
    if units and name in units:
        return units[name]
    if name not in UNITS:
        raise ValueError(f"no units known for {name!r}: pass units={{{name!r}: ...}}")
    return UNITS[name]


def scene_to_json(scene: Scene) -> str:
    """JSON of every `Scene` field (walls as {"kind": "plane", "normal": [nx, ny, nz]}, ...)."""
    d = dataclasses.asdict(scene)
    d["walls"] = [wall_to_dict(w) for w in scene.walls]
    return json.dumps(d)


def scene_from_json(text: str) -> Scene:
    """Inverse of `scene_to_json`: equal (and same hash) as the saved `Scene`."""
    d = json.loads(text)
    walls = tuple(wall_from_dict(w) for w in d.pop("walls"))
    return Scene(**{**d, "box": tuple(d["box"]), "walls": walls})


def _params_leaves(params: Params) -> dict:
    leaves = {}
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if dataclasses.is_dataclass(value):
            leaves.update({f"{f.name}.{g.name}": getattr(value, g.name) for g in dataclasses.fields(value)
                           if getattr(value, g.name) is not None})
        elif value is not None:
            leaves[f.name] = value
    return leaves


def params_to_json(params: Params) -> str:
    """JSON {"dtype": name, "leaves": {"normal.k_n": float or nested list, ...}} (exact)."""
    leaves = _params_leaves(params)
    dtype = np.asarray(leaves["dt"]).dtype.name
    return json.dumps({"dtype": dtype, "leaves": {k: np.asarray(v).tolist() for k, v in leaves.items()}})


def params_from_json(text: str) -> Params:
    """Inverse of `params_to_json` (same values, shapes and dtype)."""
    d = json.loads(text)
    a = {k: jnp.asarray(np.asarray(v, dtype=d["dtype"])) for k, v in d["leaves"].items()}
    tangential = (TangentialParams(a["tangential.k_t"], a.get("tangential.gamma_t"), a["tangential.mu"])
                  if "tangential.k_t" in a else None)
    groups = {}
    for group, cls in GROUPS.items():
        fields = {k.split(".", 1)[1]: v for k, v in a.items() if k.startswith(group + ".")}
        if fields:
            groups[group] = cls(**fields)
    return Params(NormalParams(a["normal.k_n"], a["normal.gamma_n"]), tangential, a["dt"], a["gravity"],
                  a["wall_offset"], **groups)


def _state_arrays(state: State) -> dict:
    """name -> numpy array for every non-None leaf (neighbour list under neighbor/)."""
    out = {f.name: np.asarray(getattr(state, f.name)) for f in dataclasses.fields(state)
           if f.name != "neighbor" and getattr(state, f.name) is not None}
    if state.neighbor is not None:
        out.update({"neighbor/idx": np.asarray(state.neighbor.idx),
                    "neighbor/reference_position": np.asarray(state.neighbor.reference_position),
                    "neighbor/error_code": np.asarray(state.neighbor.error.code)})
    return out


class RunFile:
    """An HDF5 run file (schema in the module docstring); use as a context manager.

    Args:
      path: file name.
      scene, params: written as root attributes in mode "w"; in mode "a" on an existing
        file they may be None, else must equal the stored ones.
      meta: extra root attributes (values h5py can store: numbers, strings, arrays).
      mode: "w" (create, truncate) or "a" (append to an existing run, or create).
    """

    def __init__(self, path, scene: Optional[Scene] = None, params: Optional[Params] = None,
                 meta: Optional[dict] = None, mode: str = "w"):
        if mode not in ("w", "a"):
            raise ValueError(f"mode must be 'w' or 'a', got {mode!r}")
        if meta and set(meta) & set(_RESERVED):
            raise ValueError(f"meta keys {_RESERVED} are reserved")
        self._file = h5py.File(path, mode)
        attrs = self._file.attrs
        try:
            if "scene" in attrs:
                if scene is not None and scene_from_json(attrs["scene"]) != scene:
                    raise ValueError(f"{path}: scene differs from the stored run's scene")
                if params is not None and params_to_json(params) != attrs["params"]:
                    raise ValueError(f"{path}: params differ from the stored run's params")
            else:
                if scene is None or params is None:
                    raise ValueError("a new run file needs scene and params")
                attrs.update(jaxdem_version=__version__, scene=scene_to_json(scene), params=params_to_json(params))
            attrs.update(meta or {})
            self._file.flush()
        except BaseException:
            self._file.close()
            raise

    def __enter__(self) -> "RunFile":
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def flush(self):
        self._file.flush()

    def close(self):
        if self._file.id.valid:
            self._file.close()

    def _append(self, group: str, data: dict, units: Optional[dict]):
        g = self._file.require_group(group)
        n = int(g.attrs.get("length", 0))
        arrays = {k: np.asarray(v) for k, v in data.items()}
        rows = {a.shape[0] for a in arrays.values()}
        if len(rows) != 1:
            raise ValueError(f"{group}: all arrays of a chunk need the same leading length, got {rows}")
        appendable = {k for k in g if g[k].maxshape[0] is None}
        if not n:  # first chunk (or after one torn before its commit)
            for k in appendable - set(arrays):
                del g[k]
        elif set(arrays) != appendable:
            raise ValueError(f"{group}: keys {sorted(arrays)} differ from the stored {sorted(appendable)}")
        m = rows.pop()
        for k, a in arrays.items():
            if k not in g:
                ds = g.create_dataset(k, shape=(0,) + a.shape[1:], maxshape=(None,) + a.shape[1:],
                                      dtype=a.dtype, chunks=True)
                ds.attrs["units"] = _units(k, units)
            g[k].resize(n + m, axis=0)
            g[k][n:] = a
        g.attrs["length"] = n + m
        self._file.flush()

    def append_series(self, data: dict, units: Optional[dict] = None):
        """Appends one chunk of time series.

        Args:
          data: name -> (n_rows, ...) array (0-d: one row); the same names every chunk.
          units: name -> units string for new datasets (default `UNITS[name]`).
        """
        self._append("series", {k: np.atleast_1d(v) for k, v in data.items()}, units)

    def append_profiles(self, profiles: dict, units: Optional[dict] = None):
        """Appends one time-averaged profile window.

        Args:
          profiles: "z" -> (B,) bin centres (d; equal for every window) and name -> (B,)
            (or any fixed shape) profile values, stacked into (n_windows, B).
          units: as in `append_series`.
        """
        profiles = dict(profiles)
        z = np.asarray(profiles.pop("z"))
        g = self._file.require_group("profiles")
        if "z" not in g:
            g.create_dataset("z", data=z).attrs["units"] = _units("z", units)
        elif not np.array_equal(g["z"][()], z):
            raise ValueError("profiles: z differs from the stored bin centres")
        self._append("profiles", {k: np.asarray(v)[None] for k, v in profiles.items()}, units)

    def _write_group(self, name: str, arrays: dict, attrs: dict):
        """Writes `<name>.partial` (arrays by relative path; attrs: relative group path
        -> attributes, the group's own under "" and last), then renames it to `name`."""
        f, tmp = self._file, name + ".partial"
        if tmp in f:
            del f[tmp]
        g = f.create_group(tmp)
        for k, a in arrays.items():
            g.create_dataset(k, data=a).attrs["units"] = _units(k.rsplit("/", 1)[-1], None)
        for sub in sorted(attrs, reverse=True):
            (g[sub] if sub else g).attrs.update(attrs[sub])
        f.flush()
        if name in f:
            del f[name]
        f.move(tmp, name)
        f.flush()

    def write_snapshot(self, state: State, time: float):
        """Writes /snapshots/<state.step:09d> (time in tau)."""
        step = int(state.step)
        names = ("position", "velocity", "angular_velocity", "radius", "mass", "frozen")
        arrays = {k: np.asarray(getattr(state, k)) for k in names if getattr(state, k) is not None}
        self._write_group(f"snapshots/{step:09d}", arrays, {"": {"step": step, "time": float(time)}})

    def write_final(self, profiles: dict, summary: dict):
        """Writes /final: the run's averaged profiles (name -> (B,) or (members, B)) and its
        summary (JSON-ready dict, stored as the JSON attribute `summary`)."""
        arrays = {k: np.asarray(v) for k, v in profiles.items()}
        self._write_group("final", arrays, {"": {"summary": json.dumps(summary)}})

    def write_checkpoint(self, state: State, extra: Optional[dict] = None):
        """Replaces /checkpoint with everything `load_checkpoint` needs, for one system
        or an ensemble (leading member axis on every array, attrs batch = members),
        plus the caller's `extra` arrays (name -> array, e.g. measurement accumulators)
        under /checkpoint/extra, read back by `load_checkpoint_extra`."""
        arrays, attrs = _state_payload(state)
        arrays.update({f"extra/{k}": np.asarray(v) for k, v in (extra or {}).items()})
        self._write_group("checkpoint", arrays, attrs)


def _state_payload(state: State):
    """(arrays by relative path, attrs by relative group path) of a state's checkpoint."""
    batched = state.position.ndim == 3
    step = np.asarray(state.step)
    if batched and np.any(step != step.reshape(-1)[0]):
        raise ValueError(f"ensemble members are at different steps {step.tolist()}")
    attrs = {"": {"step": int(step.reshape(-1)[0])}}
    if batched:
        attrs[""]["batch"] = int(state.position.shape[0])
    if state.neighbor is not None:
        attrs["neighbor"] = {"max_occupancy": state.neighbor.max_occupancy}
        if state.neighbor.cell_list_capacity is not None:
            attrs["neighbor"]["cell_list_capacity"] = state.neighbor.cell_list_capacity
    return _state_arrays(state), attrs


def write_state(group: h5py.Group, state: State):
    """Writes a `State` (one system, or an ensemble's batched state) into an open HDF5
    group, in the /checkpoint layout of the run file schema; `read_state` gives it back
    bit-identically. For files of the caller's own layout (e.g. a calibration's run file)."""
    arrays, attrs = _state_payload(state)
    for k, a in arrays.items():
        group.create_dataset(k, data=a).attrs["units"] = _units(k.rsplit("/", 1)[-1], None)
    for sub in sorted(attrs, reverse=True):
        (group[sub] if sub else group).attrs.update(attrs[sub])


def load_checkpoint(path, scene: Optional[Scene] = None):
    """Reads /checkpoint into a `State` that continues the run bit-identically (an
    ensemble's batched state if it was written from one).

    The neighbour list is reallocated with the saved capacities at the saved reference
    positions, then its idx, reference positions and error code are set to the saved
    arrays.

    Args:
      scene: the scene to continue with (default: the stored one).
    Returns:
      (scene, params, state); params are the file's root (first member's) params.
    """
    with h5py.File(path, "r") as f:
        scene = scene_from_json(f.attrs["scene"]) if scene is None else scene
        params = params_from_json(f.attrs["params"])
        # A .partial group alone is complete (interrupted before the rename) if it has its attrs.
        g = f["checkpoint"] if "checkpoint" in f else f.get("checkpoint.partial")
        if g is None or "step" not in g.attrs:
            raise ValueError(f"{path} has no complete checkpoint")
        return scene, params, _read_state(g, scene, path)


def read_state(group: h5py.Group, scene: Scene) -> State:
    """The `State` that `write_state` wrote into `group` (batched if it was), for
    `scene`: neighbour lists reallocated with the saved capacities, then their idx,
    reference positions and error codes set to the saved arrays."""
    if "step" not in group.attrs:
        raise ValueError(f"{group.file.filename}:{group.name} holds no complete state")
    return _read_state(group, scene, f"{group.file.filename}:{group.name}")


def _read_state(g, scene: Scene, path) -> State:
    a = {k: g[k][()] for k in g if k not in ("neighbor", "extra")}
    batch = g.attrs.get("batch")
    h = g["neighbor"] if "neighbor" in g else None
    nbr = None if h is None else dict(
        idx=h["idx"][()], ref=h["reference_position"][()], error=h["error_code"][()],
        cap=int(h.attrs["max_occupancy"]),
        cell_cap=None if h.attrs.get("cell_list_capacity") is None else int(h.attrs["cell_list_capacity"]))
    if batch is None:
        return _checkpoint_state(path, scene, a, nbr)
    members = []
    for b in range(int(batch)):
        member = lambda d, b=b: {k: v[b] for k, v in d.items() if k not in ("cap", "cell_cap")}
        members.append(_checkpoint_state(path, scene, member(a), None if nbr is None else {**nbr, **member(nbr)}))
    return jax.tree.map(lambda *x: jnp.stack(x), *members)


def _checkpoint_state(path, scene: Scene, a: dict, nbr: Optional[dict]) -> State:
    """One system's `State` from its checkpoint arrays (numpy) and neighbour data."""
    neighbor = None
    if nbr is not None:
        cap, cell_cap = nbr["cap"], nbr["cell_cap"]
        neighbor = nb.allocate(scene, jnp.asarray(a["position"]), extra_capacity=0, min_capacity=cap,
                               min_cell_capacity=cell_cap or 0, reference=jnp.asarray(nbr["ref"]), slot_multiple=1)
        if (neighbor.max_occupancy, neighbor.cell_list_capacity) != (cap, cell_cap):
            raise ValueError(f"{path}: the checkpoint's neighbour capacities do not fit its scene")
        neighbor = dataclasses.replace(neighbor, idx=jnp.asarray(nbr["idx"]),
                                       reference_position=jnp.asarray(nbr["ref"]),
                                       error=partition.PartitionError(jnp.asarray(nbr["error"])))
    fields = {f.name: None if a.get(f.name) is None else jnp.asarray(a[f.name])
              for f in dataclasses.fields(State) if f.name != "neighbor"}
    return State(neighbor=neighbor, **fields)


def load_checkpoint_extra(path) -> dict:
    """The `extra` arrays of the checkpoint (path below /checkpoint/extra -> numpy
    array; empty if none)."""
    with h5py.File(path, "r") as f:
        g = f["checkpoint"] if "checkpoint" in f else f.get("checkpoint.partial")
        if g is None or "extra" not in g:
            return {}
        out = {}
        g["extra"].visititems(lambda k, obj: out.update({k: obj[()]}) if isinstance(obj, h5py.Dataset) else None)
        return out


def read_run(path) -> dict:
    """Reads a run file into memory for analysis.

    Returns:
      {"scene": Scene, "params": Params, "meta": {attr: value}, "jaxdem_version": str,
       "series": {name: array (committed rows)}, "profiles": {"z": (B,), name: (n_windows, ...)},
       "snapshots": {step: {name: array, "time": float}}, "units": {"series/time": "tau", ...}},
      and, once a run finished, "final" (averaged profiles) and "summary" (dict).
    """
    with h5py.File(path, "r") as f:
        out = {"scene": scene_from_json(f.attrs["scene"]), "params": params_from_json(f.attrs["params"]),
               "jaxdem_version": f.attrs["jaxdem_version"],
               "meta": {k: v for k, v in f.attrs.items() if k not in _RESERVED},
               "series": {}, "profiles": {}, "snapshots": {}, "units": {}}
        for group in ("series", "profiles"):
            if group in f:
                n = int(f[group].attrs.get("length", 0))
                for k, ds in f[group].items():
                    out[group][k] = ds[()] if ds.maxshape[0] is not None else ds[:n]
                    out["units"][f"{group}/{k}"] = ds.attrs["units"]
        if "final" in f:
            out["final"] = {k: ds[()] for k, ds in f["final"].items()}
            out["summary"] = json.loads(f["final"].attrs["summary"])
        for name, g in f.get("snapshots", {}).items():
            if name.isdigit():
                out["snapshots"][int(g.attrs["step"])] = {"time": float(g.attrs["time"]),
                                                          **{k: ds[()] for k, ds in g.items()}}
    return out
