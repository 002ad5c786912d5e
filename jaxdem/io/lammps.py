"""LAMMPS files both ways, `units lj` with d = m = 1 in this package's units:
text dumps (`dump custom`) and `atom_style sphere` data files (`read_data`).

Conventions (LAMMPS `atom_style sphere`): an atom has a diameter and a density, mass =
density pi/6 diameter^3; Velocities lines carry v and the angular velocity omega. Frames
and data files written here use type 1 for mobile and 2 for frozen grains.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .. import __version__
from ..scene import Scene
from ..state import State


def exact_position(state: State) -> np.ndarray:
    """(N, 3) float64 positions: position + position_residual where the scene compensates
    its positions' rounding, else position (what the exports write)."""
    x = np.asarray(state.position, float)
    return x if state.position_residual is None else x + np.asarray(state.position_residual, float)


def _bounds(state: State, scene: Scene) -> np.ndarray:
    """(3, 2) box bounds (d): [0, L] along periodic axes; along free axes the scene
    extent widened to hold every grain (centre +- radius)."""
    x, r = exact_position(state), np.asarray(state.radius, float)[:, None]
    lo = np.where(scene.periodic, 0.0, np.minimum(0.0, (x - r).min(0)))
    hi = np.where(scene.periodic, scene.box, np.maximum(scene.box, (x + r).max(0)))
    return np.stack([lo, hi], axis=1)


def columns(*arrays) -> np.ndarray:
    return np.concatenate([np.asarray(a, float).reshape(len(arrays[0]), -1) for a in arrays], axis=1)


def write_rows(f, first_columns, values):
    """Integer leading columns, then floats with round-trip precision."""
    for ints, row in zip(first_columns, values):
        f.write(" ".join([*map(str, ints), *(repr(float(v)) for v in row)]) + "\n")


def write_lammps_dump(path, state: State, scene: Scene, step: Optional[int] = None, append: bool = False):
    """Writes one LAMMPS text dump frame (`ITEM: ATOMS id type radius x y z vx vy vz`
    [omegax omegay omegaz]; type 2 = frozen, 1 = mobile). `step` defaults to state.step."""
    n = state.n_particles
    ids = np.arange(1, n + 1)
    types = np.where(np.asarray(state.frozen), 2, 1)
    cols = [state.radius, exact_position(state), state.velocity]
    names = "id type radius x y z vx vy vz"
    if state.angular_velocity is not None:
        cols.append(state.angular_velocity)
        names += " omegax omegay omegaz"
    flags = " ".join("pp" if p else "ff" for p in scene.periodic)
    with open(path, "a" if append else "w") as f:
        f.write(f"ITEM: TIMESTEP\n{int(state.step) if step is None else step}\nITEM: NUMBER OF ATOMS\n{n}\n"
                f"ITEM: BOX BOUNDS {flags}\n")
        for lo, hi in _bounds(state, scene):
            f.write(f"{float(lo)!r} {float(hi)!r}\n")
        f.write(f"ITEM: ATOMS {names}\n")
        write_rows(f, zip(ids, types), columns(*cols))


def write_lammps_data(path, state: State, scene: Scene):
    """Writes a LAMMPS `atom_style sphere` data file (units lj, d = m = 1 in this
    package's units): Atoms `id type diameter density x y z` with density =
    mass / (pi/6 diameter^3), and Velocities `id vx vy vz wx wy wz` (zero spin when not
    rotating). Types: 1 mobile, 2 frozen. Box bounds as in `write_lammps_dump`."""
    n = state.n_particles
    ids = np.arange(1, n + 1)
    types = np.where(np.asarray(state.frozen), 2, 1)
    diameter = 2.0 * np.asarray(state.radius, float)
    density = np.asarray(state.mass, float) / (np.pi / 6.0 * diameter ** 3)
    omega = np.zeros((n, 3)) if state.angular_velocity is None else state.angular_velocity
    with open(path, "w") as f:
        f.write(f"LAMMPS data file written by jaxdem {__version__}\n\n{n} atoms\n2 atom types\n\n")
        for (lo, hi), axis in zip(_bounds(state, scene), "xyz"):
            f.write(f"{float(lo)!r} {float(hi)!r} {axis}lo {axis}hi\n")
        f.write("\nAtoms # sphere\n\n")
        write_rows(f, zip(ids, types), columns(diameter, density, exact_position(state)))
        f.write("\nVelocities\n\n")
        write_rows(f, ((i,) for i in ids), columns(state.velocity, omega))


class LammpsFormatError(ValueError):
    """A LAMMPS file this reader cannot read; the message names the file and line."""


def _fail(path, line_no, what):
    raise LammpsFormatError(f"{path}:{line_no}: {what}")


_HEADER_KEYS = {"atoms": 1, "atom types": 2}
_SECTIONS = ("Atoms", "Velocities", "Masses", "Ellipsoids", "Lines", "Triangles", "Bodies", "Bonds", "Angles",
             "Dihedrals", "Impropers", "Pair Coeffs", "PairIJ Coeffs", "Bond Coeffs", "Angle Coeffs")


def read_lammps_data(path) -> dict:
    """Reads a LAMMPS `atom_style sphere` data file (`write_data`, or `write_lammps_data`).

    Atoms lines `id type diameter density x y z [ix iy iz]`; Velocities lines
    `id vx vy vz wx wy wz`; other sections are skipped. A zero diameter (a point
    particle) or a triclinic box is refused. Rows come back sorted by atom id.

    Returns:
      dict of numpy arrays: id (N,), type (N,), position (N, 3, d), velocity (N, 3,
      d/tau; zero without a Velocities section), angular_velocity (N, 3, rad/tau),
      radius (N,) = diameter/2, mass (N,) = density pi/6 diameter^3, image (N, 3) image
      flags (zero when absent), box (3, 2) lower and upper bounds (d).
    """
    with open(path) as f:
        lines = f.read().splitlines()
    n_atoms, box, section, atoms, vels = None, np.full((3, 2), np.nan), None, {}, {}
    for no, raw in enumerate(lines[1:], start=2):  # the first line is a title
        text = raw.split("#")[0].strip()
        if not text:
            continue
        name = next((s for s in _SECTIONS if text == s), None)
        if name is not None:
            section = name
            if name == "Atoms" and "#" in raw and raw.split("#", 1)[1].strip() not in ("", "sphere"):
                _fail(path, no, f"Atoms of style {raw.split('#', 1)[1].strip()!r}: only atom_style sphere is read")
            continue
        if section is None:  # header
            words = text.split()
            if text.endswith(" atoms"):
                n_atoms = int(words[0])
            elif text.endswith("xy xz yz"):
                _fail(path, no, "a triclinic box (xy xz yz): only orthogonal boxes are read")
            elif len(words) == 4 and words[2][1:] == "lo" and words[3][1:] == "hi" and words[2][0] in "xyz":
                box["xyz".index(words[2][0])] = [float(words[0]), float(words[1])]
            continue
        words = text.split()
        try:
            if section == "Atoms":
                if len(words) not in (7, 10):
                    _fail(path, no, f"an Atoms line of atom_style sphere has 7 or 10 columns "
                                    f"(id type diameter density x y z [ix iy iz]), this one {len(words)}")
                atoms[int(words[0])] = [int(words[1]), *map(float, words[2:7]),
                                        *(map(int, words[7:10]) if len(words) == 10 else (0, 0, 0))]
            elif section == "Velocities":
                if len(words) != 7:
                    _fail(path, no, f"a Velocities line of atom_style sphere has 7 columns (id vx vy vz wx wy wz), "
                                    f"this one {len(words)}")
                vels[int(words[0])] = list(map(float, words[1:7]))
        except ValueError as err:
            if isinstance(err, LammpsFormatError):
                raise
            _fail(path, no, f"not a number in {raw.strip()!r}")
    if n_atoms is None:
        _fail(path, 1, "no 'N atoms' line in the header")
    if np.isnan(box).any():
        _fail(path, 1, "the header lacks a box line (xlo xhi, ylo yhi, zlo zhi)")
    if len(atoms) != n_atoms:
        _fail(path, len(lines), f"the header promises {n_atoms} atoms, the Atoms section holds {len(atoms)}")
    ids = np.asarray(sorted(atoms))
    a = np.asarray([atoms[i] for i in ids], float)
    diameter = a[:, 1]
    if np.any(diameter <= 0):
        _fail(path, 1, f"atom {int(ids[np.argmax(diameter <= 0)])} has diameter {diameter.min()}: grains need d > 0")
    v = np.asarray([vels.get(int(i), [0.0] * 6) for i in ids], float)
    return dict(id=ids, type=a[:, 0].astype(int), position=a[:, 3:6], velocity=v[:, :3], angular_velocity=v[:, 3:],
                radius=0.5 * diameter, mass=a[:, 2] * np.pi / 6.0 * diameter ** 3, image=a[:, 6:9].astype(int),
                box=box)


def read_lammps_dump(path) -> list:
    """Reads every frame of a LAMMPS text dump (`dump custom`, or `write_lammps_dump`).

    Columns are found by name; scaled coordinates xs ys zs become x y z. Rows are sorted
    by id when an id column is present.

    Returns:
      list of dicts, one per frame: step (int), box (3, 2) bounds, boundary (3 LAMMPS
      flag strings, e.g. "pp", "fm"), and one (N,) array per column name (id and type
      as integers).
    """
    with open(path) as f:
        lines = f.read().splitlines()
    frames, i = [], 0
    while i < len(lines):
        if not lines[i].strip():
            i += 1
            continue
        if lines[i].strip() != "ITEM: TIMESTEP" or i + 9 > len(lines):
            _fail(path, i + 1, f"expected 'ITEM: TIMESTEP' and a frame header, got {lines[i].strip()!r}")
        try:
            step, n = int(lines[i + 1]), int(lines[i + 3])
            bounds = np.asarray([[float(x) for x in lines[i + 5 + a].split()[:2]] for a in range(3)])
        except (ValueError, IndexError):
            _fail(path, i + 2, "a malformed frame header (timestep, number of atoms, box bounds)")
        header = lines[i + 4].split()
        if "xy" in header:
            _fail(path, i + 5, "a triclinic box: only orthogonal boxes are read")
        flags = header[3:6]
        if not lines[i + 8].startswith("ITEM: ATOMS"):
            _fail(path, i + 9, f"expected 'ITEM: ATOMS ...', got {lines[i + 8].strip()!r}")
        names = lines[i + 8].split()[2:]
        rows = lines[i + 9:i + 9 + n]
        if len(rows) < n:
            _fail(path, len(lines), f"the frame at step {step} promises {n} atoms, the file ends after {len(rows)}")
        try:
            data = np.asarray([[float(x) for x in r.split()] for r in rows], float).reshape(n, -1)
        except ValueError:
            _fail(path, i + 10, f"a row of the frame at step {step} is not {len(names)} numbers")
        if data.shape[1] != len(names):
            _fail(path, i + 10, f"the frame at step {step} has {data.shape[1]} columns, its header {len(names)}")
        frame = dict(step=step, box=bounds, boundary=flags)
        order = np.argsort(data[:, names.index("id")], kind="stable") if "id" in names else np.arange(n)
        for k, name in enumerate(names):
            col = data[order, k]
            frame[name] = col.astype(int) if name in ("id", "type") else col
        for a, axis in enumerate("xyz"):
            if axis + "s" in frame and axis not in frame:
                frame[axis] = bounds[a, 0] + frame.pop(axis + "s") * (bounds[a, 1] - bounds[a, 0])
        frames.append(frame)
        i += 9 + n
    return frames
