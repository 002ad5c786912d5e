"""Files: HDF5 run files with bit-exact restarts (`runfile`), LAMMPS dumps and data
files both ways (`lammps`), extended XYZ (`extxyz`), JSON-ready values (`json`)."""
from .extxyz import write_extxyz
from .json import jsonable
from .lammps import (LammpsFormatError, exact_position, read_lammps_data, read_lammps_dump, write_lammps_data,
                     write_lammps_dump)
from .runfile import (UNITS, RunFile, load_checkpoint, load_checkpoint_extra, params_from_json, params_to_json,
                      read_run, read_state, scene_from_json, scene_to_json, write_state)

__all__ = ["LammpsFormatError", "RunFile", "UNITS", "exact_position", "jsonable", "load_checkpoint",
           "load_checkpoint_extra", "params_from_json", "params_to_json", "read_lammps_data", "read_lammps_dump",
           "read_run", "read_state",
           "scene_from_json", "scene_to_json", "write_extxyz", "write_lammps_data", "write_lammps_dump", "write_state"]
