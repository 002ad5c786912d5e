"""Calibration targets: measured collision data, one record per kind, validated on load.

Units are the simulator's (d = 1, m = 1, g = 1, tau = sqrt(d/g)); a table measured in SI
units is converted by the user with the grain's diameter, mass and g.

`Restitution`: normal impacts (two equal spheres, or a sphere on a flat wall), one row
per impact speed. CSV columns:
  v_normal      approach speed along the normal, d/tau, > 0                 (required)
  e_n           normal restitution coefficient, in (0, 1]                    (required)
  t_c           contact duration, tau, > 0                                   (optional)
  max_overlap   largest overlap during the contact, d, > 0                   (optional)
  sigma_e_n, sigma_t_c, sigma_max_overlap
                measurement error (one standard deviation, same unit), > 0   (optional)

`ObliqueImpacts`: a sphere hitting a flat wall (or a resting equal sphere) at an
incidence angle from the normal, without spin (Chung & Ooi 2011, tests 6 and 7). CSV columns:
  incidence_deg      angle of the incoming centre velocity from the normal, [0, 90)  (required)
  rebound_angle_deg  angle of the outgoing centre velocity from the normal, degrees,
                     positive on the side the sphere came from, in (-90, 90)        (required)
  vt_ratio           v_t,out / v_t,in of the centre velocity (incidence > 0)        (optional)
  spin_out           angular velocity after impact, rad/tau, about n x t (the sense
                     in which rolling without slip on the wall turns: R w = v_t)    (optional)
  speed              impact speed |v|, d/tau, > 0 (default: the fit's --speed)      (optional)
  sigma              error of rebound_angle_deg (degrees), > 0                      (optional)
  sigma_vt_ratio, sigma_spin_out                                                    (optional)

`FlowRuleTargets`: steady flow of a layer down a rough incline (Pouliquen 1999; Silbert et
al. 2001), one row per (angle, thickness). CSV columns:
  theta_deg     tilt angle of the incline, degrees, in (0, 90)                  (required)
  h             thickness of the flowing layer, d, > MIN_FLOW_HEIGHT             (flow rows)
  mean_vx       mean x velocity of the flowing grains in steady flow, d/tau, > 0 (flow rows)
  sigma         its measurement error, d/tau, > 0                               (optional)
  h_stop        thickness at which the flow at theta_deg stops, d, > 0          (h_stop rows)
A row is a flow row (h and mean_vx, h_stop empty) or an h_stop row (h_stop alone).

An empty cell in an optional column means "not measured in this row" and is left out of
the fit; text that is not a number, NaN and inf are refused wherever they appear.
"""
from __future__ import annotations

import csv
import dataclasses
import math
import os
from typing import Optional

import numpy as np


class TargetError(ValueError):
    """Bad target data: the message names the file, line, row and column."""


@dataclasses.dataclass(frozen=True)
class Column:
    """One CSV column: name, unit (for messages), required, and the valid range
    low < value (low_open) or low <= value, value < high (high_open) or value <= high."""

    name: str
    unit: str
    required: bool
    low: Optional[float] = None
    high: Optional[float] = None
    low_open: bool = True
    high_open: bool = True

    def range_text(self) -> str:
        lo = "" if self.low is None else f"{self.low:g} {'<' if self.low_open else '<='} "
        hi = "" if self.high is None else f" {'<' if self.high_open else '<='} {self.high:g}"
        return f"{lo}{self.name}{hi}" + (f" ({self.unit})" if self.unit else "")

    def check(self, value: float) -> bool:
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            return False
        return True


def _positive(name, unit):
    return Column(name, unit, False, 0.0)


RESTITUTION_COLUMNS = (
    Column("v_normal", "d/tau", True, 0.0),
    Column("e_n", "", True, 0.0, 1.0, high_open=False),
    _positive("t_c", "tau"),
    _positive("max_overlap", "d"),
    _positive("sigma_e_n", ""),
    _positive("sigma_t_c", "tau"),
    _positive("sigma_max_overlap", "d"),
)

IMPACT_COLUMNS = (
    Column("incidence_deg", "degrees", True, 0.0, 90.0, low_open=False),
    Column("rebound_angle_deg", "degrees", True, -90.0, 90.0),
    Column("vt_ratio", "", False),
    Column("spin_out", "rad/tau", False),
    _positive("speed", "d/tau"),
    _positive("sigma", "degrees"),
    _positive("sigma_vt_ratio", ""),
    _positive("sigma_spin_out", "rad/tau"),
)


def _check_columns(values: dict, columns, source: str, lines=None):
    """Range-checks every present value; values: name -> (n,) float array with NaN
    for empty optional cells. Raises TargetError naming source, line, row, column."""
    n = len(next(iter(values.values())))
    for col in columns:
        if col.name not in values:
            continue
        v = values[col.name]
        for r in range(n):
            if np.isnan(v[r]) and not col.required:
                continue
            if not (math.isfinite(v[r]) and col.check(v[r])):
                where = f"line {lines[r]}, row {r + 1}" if lines is not None else f"row {r + 1}"
                raise TargetError(f"{source}: {where}, column {col.name!r}: {float(v[r])!r} is outside the valid "
                                  f"range {col.range_text()}")


def read_csv(path: str, columns) -> dict:
    """Reads a CSV table with a header row into name -> (n,) float arrays (NaN for an
    empty optional cell). Refuses, naming file, line, row and column: a missing file,
    a missing required column, an unknown column, a wrong number of cells, a cell that
    is not a number, NaN or inf, a value out of range, an empty table."""
    known = {c.name: c for c in columns}
    if not os.path.isfile(path):
        raise TargetError(f"{path}: no such file")
    try:
        with open(path, newline="") as f:
            rows = [(i + 1, row) for i, row in enumerate(csv.reader(f)) if any(c.strip() for c in row)]
    except UnicodeDecodeError as err:
        raise TargetError(f"{path}: not a text CSV file ({err.reason})") from None
    except csv.Error as err:
        raise TargetError(f"{path}: not a readable CSV file ({err})") from None
    if not rows:
        raise TargetError(f"{path}: empty file (expected a header row: "
                          f"{', '.join(c.name for c in columns if c.required)}, ...)")
    header_line, header = rows[0]
    header = [h.strip() for h in header]
    for h in header:
        if h not in known:
            raise TargetError(f"{path}: line {header_line}: unknown column {h!r} (columns: "
                              f"{', '.join(known)})")
    if len(set(header)) != len(header):
        raise TargetError(f"{path}: line {header_line}: a column appears twice in the header {header}")
    for c in columns:
        if c.required and c.name not in header:
            raise TargetError(f"{path}: missing column {c.name!r} (required: "
                              f"{', '.join(x.name for x in columns if x.required)})")
    data = rows[1:]
    if not data:
        raise TargetError(f"{path}: no data rows after the header")
    values = {h: np.full(len(data), np.nan) for h in header}
    lines = []
    for r, (line, cells) in enumerate(data):
        lines.append(line)
        if len(cells) != len(header):
            raise TargetError(f"{path}: line {line}, row {r + 1}: {len(cells)} cells, the header has "
                              f"{len(header)}")
        for h, cell in zip(header, cells):
            cell = cell.strip()
            if cell == "":
                if known[h].required:
                    raise TargetError(f"{path}: line {line}, row {r + 1}, column {h!r}: empty (required)")
                continue
            try:
                x = float(cell)
            except ValueError:
                raise TargetError(f"{path}: line {line}, row {r + 1}, column {h!r}: {cell!r} is not a "
                                  "number") from None
            if not math.isfinite(x):
                raise TargetError(f"{path}: line {line}, row {r + 1}, column {h!r}: {cell!r} is not a "
                                  "finite number")
            values[h][r] = x
    _check_columns(values, columns, path, lines)
    return values


@dataclasses.dataclass(frozen=True)
class Restitution:
    """Normal impacts at speeds `v_normal` (d/tau) with restitution `e_n`, optionally the
    contact time `t_c` (tau) and peak overlap `max_overlap` (d); NaN = not measured.
    sigma_*: measurement errors (None: not given). `source` names the data in messages."""

    v_normal: np.ndarray
    e_n: np.ndarray
    t_c: Optional[np.ndarray] = None
    max_overlap: Optional[np.ndarray] = None
    sigma_e_n: Optional[np.ndarray] = None
    sigma_t_c: Optional[np.ndarray] = None
    sigma_max_overlap: Optional[np.ndarray] = None
    source: str = "restitution targets"

    OBSERVABLES = ("e_n", "t_c", "max_overlap")

    def __post_init__(self):
        _as_columns(self, RESTITUTION_COLUMNS)

    @classmethod
    def from_csv(cls, path: str) -> "Restitution":
        return cls(**read_csv(path, RESTITUTION_COLUMNS), source=path)

    @property
    def n_rows(self) -> int:
        return len(self.v_normal)


@dataclasses.dataclass(frozen=True)
class ObliqueImpacts:
    """Oblique impacts without incoming spin: incidence and rebound angles (degrees from
    the normal), optionally vt_ratio, spin_out (rad/tau) and per-row speed (d/tau);
    NaN = not measured. sigma (rebound angle, degrees), sigma_vt_ratio, sigma_spin_out:
    measurement errors (None: not given)."""

    incidence_deg: np.ndarray
    rebound_angle_deg: np.ndarray
    vt_ratio: Optional[np.ndarray] = None
    spin_out: Optional[np.ndarray] = None
    speed: Optional[np.ndarray] = None
    sigma: Optional[np.ndarray] = None
    sigma_vt_ratio: Optional[np.ndarray] = None
    sigma_spin_out: Optional[np.ndarray] = None
    source: str = "impact targets"

    OBSERVABLES = ("rebound_angle_deg", "vt_ratio", "spin_out")

    def __post_init__(self):
        _as_columns(self, IMPACT_COLUMNS)
        if self.vt_ratio is not None:
            bad = np.flatnonzero(~np.isnan(self.vt_ratio) & (self.incidence_deg == 0))
            if bad.size:
                raise TargetError(f"{self.source}: row {bad[0] + 1}, column 'vt_ratio': undefined for a head-on "
                                  "impact (incidence_deg = 0: no incoming tangential velocity); leave it empty")

    @classmethod
    def from_csv(cls, path: str) -> "ObliqueImpacts":
        return cls(**read_csv(path, IMPACT_COLUMNS), source=path)

    @property
    def n_rows(self) -> int:
        return len(self.incidence_deg)


def _as_columns(record, columns):
    """Converts a record's fields to float arrays of one length and range-checks them."""
    values = {}
    n = None
    for col in columns:
        v = getattr(record, col.name)
        if v is None:
            continue
        a = np.atleast_1d(np.asarray(v, dtype=float))
        if a.ndim != 1:
            raise TargetError(f"{record.source}: column {col.name!r} must be one value per row, got shape {a.shape}")
        if n is None:
            n = len(a)
        elif len(a) != n:
            raise TargetError(f"{record.source}: column {col.name!r} has {len(a)} rows, the table {n}")
        object.__setattr__(record, col.name, a)
        values[col.name] = a
    if not n:
        raise TargetError(f"{record.source}: no rows")
    _check_columns(values, columns, record.source)


def sigma_column(name: str) -> str:
    """The column holding observable `name`'s measurement error ("sigma" for the
    rebound angle, as tables of impacts usually carry one error, "sigma_<name>" else)."""
    return "sigma" if name == "rebound_angle_deg" else f"sigma_{name}"


def observed(targets, name) -> Optional[np.ndarray]:
    """Mask (n,) of the rows where observable `name` was measured, or None if never."""
    v = getattr(targets, name, None)
    if v is None:
        return None
    mask = ~np.isnan(v)
    return mask if mask.any() else None


# A flow row's layer must be thicker than this (d): the steady-flow verdict
# (`jaxdem.analysis.steady_flow`) needs bulk slabs 3 d from both base and surface.
MIN_FLOW_HEIGHT = 6.0

FLOW_RULE_COLUMNS = (
    Column("theta_deg", "degrees", True, 0.0, 90.0),
    _positive("h", "d"),
    Column("mean_vx", "d/tau", False, 0.0),
    _positive("sigma", "d/tau"),
    _positive("h_stop", "d"),
)


@dataclasses.dataclass(frozen=True)
class FlowRuleTargets:
    """Steady chute flows: per flow row the tilt `theta_deg` (degrees), the layer
    thickness `h` (d) and its steady mean velocity `mean_vx` (d/tau), optionally `sigma`
    (d/tau); h_stop rows (thickness `h_stop` (d) at which the flow at `theta_deg`
    stops) are kept apart in `stop_theta_deg`, `stop_h`. `source` names the data in messages."""

    theta_deg: np.ndarray
    h: np.ndarray
    mean_vx: np.ndarray
    sigma: Optional[np.ndarray] = None
    stop_theta_deg: Optional[np.ndarray] = None
    stop_h: Optional[np.ndarray] = None
    source: str = "flow-rule targets"
    lines: Optional[tuple] = None  # the CSV line of each flow row (for messages)

    def __post_init__(self):
        _as_columns(self, FLOW_RULE_COLUMNS[:4])
        for r in np.flatnonzero(self.h <= MIN_FLOW_HEIGHT):
            raise TargetError(f"{self.where(r)}, column 'h': {self.h[r]:g} d is too thin to simulate here: a layer "
                              f"of at most {MIN_FLOW_HEIGHT:g} d has no bulk slabs 3 d from base and surface, so its "
                              f"flow can never be judged steady (h > {MIN_FLOW_HEIGHT:g} d)")
        for name in ("stop_theta_deg", "stop_h"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, np.atleast_1d(np.asarray(getattr(self, name), dtype=float)))

    @classmethod
    def from_csv(cls, path: str) -> "FlowRuleTargets":
        v = read_csv(path, FLOW_RULE_COLUMNS)
        lines = _data_lines(path)
        n = len(v["theta_deg"])
        missing = lambda name: np.isnan(v[name]) if name in v else np.ones(n, bool)
        stop = ~missing("h_stop")
        for r in range(n):
            where = f"{path}: line {lines[r]}, row {r + 1}"
            if stop[r]:
                extra = [c for c in ("h", "mean_vx", "sigma") if not missing(c)[r]]
                if extra:
                    raise TargetError(f"{where}: an h_stop row takes theta_deg and h_stop only; column "
                                      f"{extra[0]!r} must be empty there (put the flow in a row of its own)")
            else:
                absent = [c for c in ("h", "mean_vx") if missing(c)[r]]
                if absent:
                    raise TargetError(f"{where}, column {absent[0]!r}: empty; a flow row needs h and mean_vx "
                                      "(an h_stop row needs h_stop)")
        flow = ~stop
        if not flow.any():
            raise TargetError(f"{path}: no flow rows (h, mean_vx); h_stop rows alone cannot be fitted")
        sigma = v["sigma"][flow] if "sigma" in v else None
        return cls(v["theta_deg"][flow], v["h"][flow], v["mean_vx"][flow], sigma,
                   v["theta_deg"][stop] if stop.any() else None, v["h_stop"][stop] if stop.any() else None,
                   source=path, lines=tuple(np.asarray(lines)[flow].tolist()))

    @property
    def n_rows(self) -> int:
        return len(self.theta_deg)

    def where(self, r: int) -> str:
        """Row r of the flow rows, as messages name it."""
        return f"{self.source}: " + (f"line {self.lines[r]}, " if self.lines else "") + f"flow row {r + 1}"

    def check_unique(self):
        """Refuses a (theta_deg, h) pair given twice (one simulated member answers both),
        and a (theta_deg, h_stop) pair given twice."""
        seen = {}
        for r, key in enumerate(zip(self.theta_deg.tolist(), self.h.tolist())):
            if key in seen:
                raise TargetError(f"{self.where(r)}: theta_deg = {key[0]:g}, h = {key[1]:g} repeats "
                                  f"{self.where(seen[key]).split(': ', 1)[1]}; give each (theta_deg, h) once")
            seen[key] = r
        seen = {}
        for r, key in enumerate(zip([] if self.stop_h is None else self.stop_theta_deg.tolist(),
                                    [] if self.stop_h is None else self.stop_h.tolist())):
            if key in seen:
                raise TargetError(f"{self.source}: h_stop row {r + 1}: theta_deg = {key[0]:g}, h_stop = {key[1]:g} "
                                  f"repeats h_stop row {seen[key] + 1}; give each (theta_deg, h_stop) once")
            seen[key] = r


def _data_lines(path):
    """The file line of each data row (after the header; blank lines skipped), as read_csv counts them."""
    with open(path, newline="") as f:
        rows = [i + 1 for i, row in enumerate(csv.reader(f)) if any(c.strip() for c in row)]
    return rows[1:]
