"""Calibration of contact parameters by gradients through the engine's collisions.

The layer above the library (`jaxdem` never imports it): targets (`targets`), the
forward model (`collisions`), the parameter space (`space`), the optax fit with its
uncertainty and identifiability (`fitting`), figures (`diagnostics`, `plot`) and the
`jaxdem calibrate` command (`cli`, which `jaxdem --help` loads: the names below are
imported on first use, so that loading it does not import jax); for flow-rule data the
chute ensembles (`chutes`), the secant fit (`secant`), impact rows beside the flows
(`restitution_rows`), the run file (`fitfile`) and its command (`flow_rule_cli`).
"""
import importlib

_EXPORTS = {"CollisionModel": "collisions", "ImpactSetup": "setup", "FitResult": "fitting", "fit": "fitting",
            "ParameterSpace": "space", "ObliqueImpacts": "targets", "Restitution": "targets",
            "TargetError": "targets"}
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
