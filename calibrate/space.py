"""The parameter space of a fit: which material parameters move, in which coordinates.

The optimiser sees one pytree with a leaf per material parameter of the setup
(`setup.material_names`). Fitted leaves hold ln p: every material parameter is
positive (or non-negative), and a log map keeps it so without clipping and makes steps
relative (a factor, whatever the unit). Frozen leaves hold p itself and the optimiser's
updates for them are zeroed by `optax.freeze` (the mask of `ParameterSpace.frozen`), so
they come back bit for bit.

A start of exactly 0 (allowed for gamma_n, mu, k_t_ratio, gamma_t) has no logarithm:
the fit starts at `START_FLOOR` instead (stated in the result as its start).
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

# name: (unit, lowest valid value, is the lower bound open)
PARAMETERS = {
    "k_n": ("mg/d (Hertz: mg/d per sqrt-strain factor)", 0.0, True),
    "gamma_n": ("1/tau", 0.0, False),
    "k_t_ratio": ("k_t / k_n", 0.0, False),
    "mu": ("", 0.0, False),
    "gamma_t": ("1/tau", 0.0, False),
}
START_FLOOR = {"gamma_n": 1e-3, "k_t_ratio": 1e-4, "mu": 1e-4, "gamma_t": 1e-3}


@dataclasses.dataclass(frozen=True)
class ParameterSpace:
    """Material parameters `values` (name -> float: start values of the fitted ones,
    fixed values of the rest) and the names in `fit`."""

    values: dict
    fit: tuple

    def __post_init__(self):
        object.__setattr__(self, "fit", tuple(self.fit))
        object.__setattr__(self, "values", {k: float(v) for k, v in self.values.items()})
        for name, v in self.values.items():
            if name not in PARAMETERS:
                raise ValueError(f"unknown material parameter {name!r} (known: {', '.join(PARAMETERS)})")
            unit, low, low_open = PARAMETERS[name]
            if not math.isfinite(v) or (v <= low if low_open else v < low):
                raise ValueError(f"{name} must be {'>' if low_open else '>='} {low:g} ({unit}), got {v}")
        if not self.fit:
            raise ValueError("fit: name at least one parameter to fit")
        for name in self.fit:
            if name not in self.values:
                raise ValueError(f"fit: {name!r} is not a parameter of this setup (parameters: "
                                 f"{', '.join(self.values)})")
        if len(set(self.fit)) != len(self.fit):
            raise ValueError(f"fit: a parameter is named twice in {self.fit}")

    @property
    def frozen(self) -> dict:
        """name -> True where the parameter is frozen (the `optax.freeze` mask)."""
        return {k: k not in self.fit for k in self.values}

    @property
    def start(self) -> dict:
        """Start values as the fit uses them (zeros raised to START_FLOOR)."""
        return {k: (max(v, START_FLOOR.get(k, 0.0)) if k in self.fit else v) for k, v in self.values.items()}

    def init(self, dtype) -> dict:
        """The optimiser's start: ln p for fitted parameters, p for frozen ones."""
        return {k: jnp.asarray(math.log(v) if k in self.fit else v, dtype) for k, v in self.start.items()}

    def material(self, x: dict) -> dict:
        """Material parameters (physical) from the optimiser's coordinates."""
        return material(x, self.fit)


def material(x: dict, fit: tuple) -> dict:
    """Material parameters from optimiser coordinates x: exp for the `fit` names."""
    return {k: (jnp.exp(v) if k in fit else v) for k, v in x.items()}
