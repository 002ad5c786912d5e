"""Normal sub-models: the elastic force f(overlap) k_n overlap along the normal.

f is the law's prefactor (PHYSICS of the README, "Conventions"): 1 for Hooke;
sqrt(overlap/d) for Hertz as the Silbert papers write it; sqrt(overlap R_eff) for
LAMMPS's gran/hertz/history. The damping sub-model scales its dashpot by the same f.
Each sub-model also gives the binary contact time and the prefactor at the peak of an
impact, which the time-step checks use (`validate.check_time_step`).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .parameters import Parameter
from .vectors import safe_sqrt

K_N = Parameter("k_n", "normal", "mg/d (Hertz: mg/d per sqrt-strain factor)", 0.0, True, 2e5)
HERTZ_TIME = 3.218  # undamped Hertz contact time in units of (m_eff/k)^(2/5) v^(-1/5)


@dataclasses.dataclass(frozen=True)
class HookeNormal:
    """F = k_n overlap (linear spring)."""

    name = "hooke"
    parameters = (K_N,)

    def prefactor(self, overlap, mask, r_eff):
        return None

    def energy(self, k_n, overlap, r_eff):
        """Elastic energy k_n overlap^2 / 2 (mg d)."""
        return 0.5 * k_n * overlap * overlap

    def static_overlap(self, k_n, force, r_eff):
        """Overlap (d) whose spring force is `force` (mg): force / k_n."""
        return force / k_n

    def contact_time(self, k_n, gamma_n, m_eff, r_eff, impact_speed):
        """pi / sqrt(k_n/m_eff - gamma_n^2/4) (tau); the undamped value when overdamped."""
        w2 = k_n / m_eff - 0.25 * gamma_n ** 2
        w2 = jnp.where(w2 > 0, w2, k_n / m_eff)
        return jnp.pi / jnp.sqrt(w2)

    def peak_prefactor(self, k_n, m_eff, r_eff, impact_speed):
        return 1.0


@dataclasses.dataclass(frozen=True)
class HertzNormal:
    """F = f(overlap) k_n overlap with f = sqrt(overlap/d) (d = 1), the Hertz law as the
    Silbert papers write it, or with `lammps=True` f = sqrt(overlap R_eff) as LAMMPS
    gran/hertz/history (R_eff = R_i R_j/(R_i + R_j); against a wall R_i on a plane,
    R_i R_w/(R_i + R_w) on a curved one: `walls`). For
    monodisperse d = 1 grains, k_n of the LAMMPS form = 2 k_n of the other."""

    lammps: bool = False
    parameters = (K_N,)

    @property
    def name(self):
        return "hertz_lammps" if self.lammps else "hertz"

    def prefactor(self, overlap, mask, r_eff):
        return safe_sqrt(overlap * r_eff if self.lammps else overlap, mask & (overlap > 0))

    def energy(self, k_n, overlap, r_eff):
        """Elastic energy (2/5) k overlap^(5/2) (mg d), k = `stiffness`."""
        return 0.4 * self.stiffness(k_n, r_eff) * overlap * overlap * safe_sqrt(overlap, overlap > 0)

    def stiffness(self, k_n, r_eff):
        """k of F = k overlap^(3/2)."""
        return k_n * jnp.sqrt(r_eff) if self.lammps else k_n

    def static_overlap(self, k_n, force, r_eff):
        """Overlap (d) whose spring force is `force` (mg): (force / k)^(2/3)."""
        return (force / self.stiffness(k_n, r_eff)) ** (2.0 / 3.0)

    def contact_time(self, k_n, gamma_n, m_eff, r_eff, impact_speed):
        """Undamped 3.218 (m_eff/k)^(2/5) v^(-1/5) (tau) at `impact_speed` (d/tau)."""
        return HERTZ_TIME * (m_eff / self.stiffness(k_n, r_eff)) ** 0.4 * impact_speed ** -0.2

    def peak_prefactor(self, k_n, m_eff, r_eff, impact_speed):
        """f at the undamped peak overlap (5 m_eff v^2 / (4 k))^(2/5) of an impact."""
        delta = (1.25 * m_eff * impact_speed ** 2 / self.stiffness(k_n, r_eff)) ** 0.4
        return jnp.sqrt(delta * r_eff if self.lammps else delta)
