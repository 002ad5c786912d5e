"""What collides and how it is simulated (`ImpactSetup`), and the material parameters
of a setup; what the chutes of a flow-rule fit share (`ChuteSetup`). Plain Python (no
jax): the command line checks a fit against it before the engine is imported."""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Literal, Optional

STEPS_PER_CONTACT = 200


@dataclasses.dataclass(frozen=True)
class ImpactSetup:
    """What collides, and how it is simulated (static).

    Attributes:
      model: normal law, "hooke", "hertz" or "hertz_lammps" (`jaxdem.Scene.normal`).
      wall: sphere on the flat wall z = 0 (m_eff = m) instead of two equal spheres
        (m_eff = m/2).
      friction: tangential history spring with Coulomb cap and rotation (the scene's
        switch, independent of the value of mu: a fit may start at mu = 0).
      tangential_damping: the tangential dashpot gamma_t (friction only).
      limit_damping: clamp F_n >= 0 (LAMMPS `limit_damping`).
      speed: impact speed |v| (d/tau) of oblique rows without a `speed` value.
      steps_per_contact: time steps per undamped contact time (dt tied to it).
      integrator, contact_edges: the engine's (`jaxdem.Scene`); the defaults
        ("extrapolated", "window") are the smooth second-order choice above; others
        serve to generate independent data and to show the sawtooth ("sampled").
      time_step: None (dt tied to t_0 as above) or a fixed dt in tau, as a LAMMPS run
        would use (with "sampled" edges this shows the sawtooth the defaults remove).
    """

    model: Literal["hooke", "hertz", "hertz_lammps"] = "hooke"
    wall: bool = False
    friction: bool = False
    tangential_damping: bool = False
    limit_damping: bool = False
    speed: float = 1.0
    steps_per_contact: int = STEPS_PER_CONTACT
    integrator: Literal["extrapolated", "lammps"] = "extrapolated"
    contact_edges: Literal["window", "sampled"] = "window"
    time_step: Optional[float] = None

    def __post_init__(self):
        if self.model not in ("hooke", "hertz", "hertz_lammps"):
            raise ValueError(f"model must be 'hooke', 'hertz' or 'hertz_lammps', got {self.model!r}")
        if not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be > 0 (d/tau), got {self.speed}")
        if int(self.steps_per_contact) != self.steps_per_contact or self.steps_per_contact < 20:
            raise ValueError(f"steps_per_contact must be a whole number >= 20, got {self.steps_per_contact}")
        if self.tangential_damping and not self.friction:
            raise ValueError("tangential_damping needs friction")
        if self.time_step is not None and not (math.isfinite(self.time_step) and self.time_step > 0):
            raise ValueError(f"time_step must be > 0 (tau), got {self.time_step}")


def material_names(setup: ImpactSetup) -> tuple:
    """The material parameters of a setup: k_n (mg/d; Hertz: per sqrt-strain factor),
    gamma_n (1/tau), and with friction k_t_ratio (k_t/k_n), mu, and gamma_t (1/tau)
    with the tangential dashpot."""
    names = ("k_n", "gamma_n")
    if setup.friction:
        names += ("k_t_ratio", "mu") + (("gamma_t",) if setup.tangential_damping else ())
    return names


@dataclasses.dataclass(frozen=True)
class ChuteSetup:
    """What every member shares: geometry (lx, ly in d, base, polydispersity), the pile
    seeds (each draws its pile's fill and, unless `base_seed` is given, its rough base:
    `jaxdem.scenes.chute.ChuteConfig`), the contact law (`material`:
    `jaxdem.scenes.chute.build`'s keyword arguments; a fit's start point overrides the
    fitted ones), the run lengths in steps (multiples of
    sample_every), the further averaging windows a member not steady at the end of an
    evaluation runs at most (`max_extensions`; `chutes.ChuteModel.evaluate`), and the
    h_stop rows' ramp (`stops`): it starts `stop_margin` degrees above the row's angle and
    lowers the tilt by `stop_rate` degrees per tau."""

    lx: float = 10.0
    ly: float = 5.0
    base: str = "rough"
    polydispersity: float = 0.0
    seeds: tuple = (0, 1)
    base_seed: Optional[int] = None
    material: dict = dataclasses.field(default_factory=dict)
    settle_steps: int = 100_000
    develop_steps: int = 200_000
    relax_steps: int = 50_000
    average_steps: int = 100_000
    sample_every: int = 1000
    max_extensions: int = 0
    stop_margin: float = 3.0
    stop_rate: float = 0.1

    def material_at(self, point: dict) -> dict:
        """`material` with the coefficients of `point` (name -> value: mu, or a resistance
        parameter such as mu_roll) in place of their values."""
        material = dict(self.material)
        resistance = dict(material.get("resistance") or {})
        material.update({k: v for k, v in point.items() if k not in resistance})
        resistance.update({k: v for k, v in point.items() if k in resistance})
        return dict(material, resistance=resistance)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "ChuteSetup":
        d = json.loads(text)
        return cls(**{**d, "seeds": tuple(d["seeds"])})
