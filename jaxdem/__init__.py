"""jaxdem: differentiable discrete-element simulation of granular matter in JAX.

The engine (jax, jax-md) is imported on first use of a name below (PEP 562), so that
`import jaxdem` and the `jaxdem` command's argument parsing stay fast.
"""
import importlib

__version__ = "0.1.0"

_EXPORTS = {  # name -> submodule defining it
    "NormalParams": "params", "Params": "params", "TangentialParams": "params", "make_params": "params",
    "CylinderWall": "walls", "ConeWall": "walls", "PlaneWall": "walls", "Scene": "scene", "State": "state",
    "step": "engine.integrate",
    "init_state": "engine.rollout", "initial_forces": "engine.rollout", "rollout": "engine.rollout",
    "run": "engine.rollout", "stack_states": "engine.rollout",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxdem' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
