"""Extended-XYZ export (ASE, OVITO)."""
from __future__ import annotations

import numpy as np

from ..scene import Scene
from ..state import State
from .lammps import columns, exact_position, write_rows


def write_extxyz(path, state: State, scene: Scene, append: bool = False):
    """Writes one extended-XYZ frame: species H (mobile) or He (frozen), symbols chosen
    so that ASE reads the file; pos (d), velo (d/tau), radius (d), omega (rad/tau) when
    rotating; Lattice = scene.box."""
    lx, ly, lz = scene.box
    props = "species:S:1:pos:R:3:velo:R:3:radius:R:1"
    cols = [exact_position(state), state.velocity, state.radius]
    if state.angular_velocity is not None:
        props += ":omega:R:3"
        cols.append(state.angular_velocity)
    pbc = " ".join("T" if p else "F" for p in scene.periodic)
    species = np.where(np.asarray(state.frozen), "He", "H")
    with open(path, "a" if append else "w") as f:
        f.write(f'{state.n_particles}\nLattice="{lx!r} 0 0 0 {ly!r} 0 0 0 {lz!r}" Properties={props} '
                f'pbc="{pbc}" step={int(state.step)}\n')
        write_rows(f, ((s,) for s in species), columns(*cols))
