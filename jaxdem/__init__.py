"""jaxdem: differentiable discrete-element simulation of granular matter in JAX."""
from .params import NormalParams, Params, TangentialParams, make_params
from .scene import PlaneWall, Scene
from .simulate import init_state, initial_forces, rollout, run, stack_states
from .state import State
from .integrate import step

__version__ = "0.1.0"
