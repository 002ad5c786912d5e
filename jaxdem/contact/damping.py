"""Damping sub-model: the normal dashpot."""
from __future__ import annotations

import dataclasses

from .parameters import Parameter

GAMMA_N = Parameter("gamma_n", "normal", "1/tau", 0.0, False, 50.0)


@dataclasses.dataclass(frozen=True)
class ViscoelasticDamping:
    """F_d = -f(overlap) gamma_n m_eff v_n, v_n the relative normal velocity (negative
    approaching), f the normal sub-model's prefactor (1 for Hooke: LAMMPS's
    mass_velocity damping; sqrt(overlap R_eff) for its Hertz: viscoelastic damping)."""

    name = "viscoelastic"
    parameters = (GAMMA_N,)

    def term(self, normal_params, m_eff, v_n):
        """gamma_n m_eff v_n (mg): the dashpot force before the prefactor is its negative."""
        return normal_params.gamma_n * m_eff * v_n

    def rate(self, normal, k_n, gamma_n, m_eff, r_eff, impact_speed):
        """Decay rate (1/tau) of a binary contact's relative normal velocity under the
        dashpot alone, f at the undamped peak overlap of an impact at `impact_speed`."""
        return gamma_n * normal.peak_prefactor(k_n, m_eff, r_eff, impact_speed)
