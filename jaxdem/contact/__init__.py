"""The contact law as a model of fixed slots (`model`): sub-models per file (`normal`,
`damping`, `tangential`, `rolling`, `twisting`), their parameters (`parameters`), the
geometry they share (`geometry`), the treatment of contact edges between steps
(`edges`) and 3-vector helpers (`vectors`)."""
from .edges import impulse_window, slip_time
from .geometry import Geometry, Relative
from .model import NORMAL, ROLLING, TWISTING, ContactModel, ContactOut, evaluate, stored_energy
from .parameters import Parameter
from .vectors import add, cross, dot, project, safe_sqrt, scale, sub

__all__ = ["ContactModel", "ContactOut", "Geometry", "NORMAL", "Parameter", "ROLLING", "Relative", "TWISTING", "add",
           "cross", "dot", "evaluate", "impulse_window", "project", "safe_sqrt", "scale", "slip_time",
           "stored_energy", "sub"]
