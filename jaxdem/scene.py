"""Static scene description: which force terms, walls and boundaries exist.

A `Scene` is frozen and hashable. It is passed to jitted functions as a static
argument, so Python branches on it decide what gets compiled: a frictionless
scene has no tangential code and no history array, a scene without walls no wall
code, a scene without rotation no angular state.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Literal, Optional

import numpy as np

from .walls import WALLS, PlaneWall  # noqa: F401  (PlaneWall: the scene's default wall, re-exported)

Boundary = Literal["periodic_xy", "periodic", "free"]
NormalLaw = Literal["hooke", "hertz", "hertz_lammps"]
Integrator = Literal["extrapolated", "lammps"]
ContactEdges = Literal["sampled", "window"]

# Pairs up to this fraction of max_diameter beyond contact are evaluated, so that a
# contact starting within the next half step gets its share of the impulse
# (contact.impulse_window); it covers approach speeds |v_n| < 2 PRECONTACT_MARGIN d/dt
# (200 d/tau at dt = 1e-4).
PRECONTACT_MARGIN = 0.01

_BOUNDARIES = ("periodic_xy", "periodic", "free")
_NORMAL_LAWS = ("hooke", "hertz", "hertz_lammps")
_INTEGRATORS = ("extrapolated", "lammps")
_CONTACT_EDGES = ("sampled", "window")
_NEIGHBOR_METHODS = ("cell", "all_pairs")
_ROLLING = ("sds",)
_TWISTING = ("sds", "marshall")


@functools.lru_cache(maxsize=None)
def _contact_model(normal, friction, tangential_damping, rolling, twisting, limit_damping, edges):
    from .contact import NORMAL, ROLLING, TWISTING, ContactModel
    from .contact.tangential import LinearHistoryTangential
    return ContactModel(normal=NORMAL[normal],
                        tangential=LinearHistoryTangential(tangential_damping) if friction else None,
                        rolling=None if rolling is None else ROLLING[rolling],
                        twisting=None if twisting is None else TWISTING[twisting],
                        limit_damping=limit_damping, edges=edges)


@dataclasses.dataclass(frozen=True)
class Scene:
    """What a simulation contains (static; hashable).

    Attributes:
      box: (Lx, Ly, Lz) in d. Periodic lengths along periodic axes; along free axes
        the extent used to lay out the cell list (grains may leave it: cells wrap,
        and the pair filter uses the true non-periodic distance).
      boundary: "periodic_xy" (chute: x, y periodic, z free), "periodic" or "free".
      normal: "hooke" (f = 1), "hertz" (f = sqrt(overlap/d), the talk's form) or
        "hertz_lammps" (f = sqrt(overlap R_i R_j/(R_i+R_j)), LAMMPS gran/hertz/history).
        For monodisperse d = 1, k_n(hertz_lammps) = 2 k_n(hertz) gives the same grain.
      friction: tangential history spring with Coulomb cap (needs k_t, mu).
      tangential_damping: the tangential dashpot gamma_t m_eff v_t (friction only).
        False: no gamma_t parameter and no dashpot code (the Silbert grain has
        gamma_t = 0); with the extrapolated integrator also no extrapolated spin.
      rotation: integrate angular velocity (torques from tangential forces).
      limit_damping: clamp F_n >= 0 (LAMMPS `limit_damping`); default False as in LAMMPS.
      walls: tuple of walls (`walls`: PlaneWall, CylinderWall, ConeWall).
      max_diameter: largest grain diameter in d (sets the neighbour cutoff).
      monodisperse: every grain has one radius and every mobile grain one mass; the
        pair kernel takes the partner's radius (and, without frozen grains, its mass)
        from the grain's own row instead of gathering them per neighbour slot: the same
        numbers, one gather fewer (two without frozen grains); init_state refuses
        unequal radii or masses.
      frozen_grains: the scene may hold frozen grains (rough walls). False compiles out
        the frozen masks (init_state refuses frozen grains).
      frozen_mass: how frozen grains act in contacts: "infinite" (default; as LAMMPS's
        `fix freeze`: m_eff = m of the mobile grain) or "own" (their own finite mass,
        m_eff = m_i m_j / (m_i + m_j), as a LAMMPS group that is not integrated and not
        frozen). Either way they are not integrated and frozen pairs do not interact.
      skin: neighbour-list skin in d; the list is rebuilt when a grain moved > skin/2.
      neighbor_method: "cell" (cell list, O(N)) or "all_pairs" (O(N^2), small N).
      integrator: "lammps" is velocity Verlet exactly as LAMMPS `fix nve/sphere`
        (damping sees half-step velocities, first order in dt for dashpots);
        "extrapolated" (default) is the same scheme with the damping evaluated at a
        full-step velocity extrapolated from the last forces (second order for t_c).
      rolling: None or "sds" (rolling resistance, `contact.rolling`; needs friction).
      twisting: None, "sds" or "marshall" (twisting resistance, `contact.twisting`).
      contact_edges: "sampled" (default, as LAMMPS): a contact force acts on the steps
        where the overlap is positive; the dashpot's jump at contact opening then makes
        e_n a sawtooth in the parameters at fixed dt. "window" (extrapolated integrator
        only): each contact force is weighted by the part of the step's impulse window
        spent in contact (`contact.impulse_window`): e_n second order at any dt and
        smooth in the parameters; d t_c/d k_n at fixed dt is then off by O(dt)
        (1.2e-3 relative at t_c/100).
      compensated_positions: carry each position's rounding error in
        `State.position_residual` (Kahan-compensated drift, the exact position being
        position + residual) and add the residuals' difference to every branch vector
        and wall height: in float32 the contact geometry then has the precision of
        the branch vector (~1e-7 d) instead of that of the position (ulp(|x|): 1.9e-6 d
        at |x| = 16-32 d), and a displacement v dt below half an ulp of x is not lost.
        Off by default (one more (N, 3) array; the same numbers as before when off).
    """

    box: tuple[float, float, float] = (20.0, 10.0, 40.0)
    boundary: Boundary = "periodic_xy"
    normal: NormalLaw = "hooke"
    friction: bool = True
    tangential_damping: bool = True
    rotation: bool = True
    limit_damping: bool = False
    walls: tuple = ()
    max_diameter: float = 1.0
    monodisperse: bool = False
    frozen_grains: bool = True
    frozen_mass: Literal["infinite", "own"] = "infinite"
    skin: float = 0.1
    neighbor_method: Literal["cell", "all_pairs"] = "cell"
    integrator: Integrator = "extrapolated"
    contact_edges: ContactEdges = "sampled"
    rolling: Optional[str] = None
    twisting: Optional[str] = None
    compensated_positions: bool = False

    def __post_init__(self):
        box = tuple(float(b) for b in self.box)
        object.__setattr__(self, "box", box)
        object.__setattr__(self, "walls", tuple(self.walls))
        if len(box) != 3 or not all(np.isfinite(b) and b > 0 for b in box):
            raise ValueError(f"Scene.box must be three finite lengths > 0 (in d), got {self.box}")
        if self.boundary not in _BOUNDARIES:
            raise ValueError(f"Scene.boundary must be one of {_BOUNDARIES}, got {self.boundary!r}")
        if self.normal not in _NORMAL_LAWS:
            raise ValueError(f"Scene.normal must be one of {_NORMAL_LAWS}, got {self.normal!r}")
        if self.integrator not in _INTEGRATORS:
            raise ValueError(f"Scene.integrator must be one of {_INTEGRATORS}, got {self.integrator!r}")
        if self.contact_edges not in _CONTACT_EDGES:
            raise ValueError(f"Scene.contact_edges must be one of {_CONTACT_EDGES}, got {self.contact_edges!r}")
        if self.contact_edges == "window" and self.integrator != "extrapolated":
            raise ValueError("Scene.contact_edges='window' needs integrator='extrapolated'")
        if self.frozen_mass not in ("infinite", "own"):
            raise ValueError(f"Scene.frozen_mass must be 'infinite' or 'own', got {self.frozen_mass!r}")
        if self.neighbor_method not in _NEIGHBOR_METHODS:
            raise ValueError(
                f"Scene.neighbor_method must be one of {_NEIGHBOR_METHODS}, got {self.neighbor_method!r}")
        if not (np.isfinite(self.max_diameter) and self.max_diameter > 0):
            raise ValueError(f"Scene.max_diameter must be > 0 (in d), got {self.max_diameter}")
        if not (np.isfinite(self.skin) and self.skin >= 0):
            raise ValueError(f"Scene.skin must be >= 0 (in d), got {self.skin}")
        if not all(isinstance(w, tuple(WALLS.values())) for w in self.walls):
            raise ValueError("Scene.walls must be a tuple of PlaneWall, CylinderWall or ConeWall")
        for slot, names in (("rolling", _ROLLING), ("twisting", _TWISTING)):
            value = getattr(self, slot)
            if value is not None and value not in names:
                raise ValueError(f"Scene.{slot} must be None or one of {names}, got {value!r}")
            if value is not None and not (self.friction and self.rotation):
                raise ValueError(f"Scene.{slot}={value!r} needs friction=True and rotation=True")
        if self.rotation and not self.friction:
            # Without tangential forces nothing can exert a torque: drop the angular state.
            object.__setattr__(self, "rotation", False)
        if not self.friction:
            object.__setattr__(self, "tangential_damping", False)

    @property
    def periodic(self) -> tuple[bool, bool, bool]:
        """Which axes are periodic."""
        return {"periodic_xy": (True, True, False), "periodic": (True, True, True),
                "free": (False, False, False)}[self.boundary]

    @property
    def cutoff(self) -> float:
        """Neighbour-list cutoff in d: the largest contact distance, the pre-contact
        margin and the skin."""
        return self.max_diameter * (1.0 + PRECONTACT_MARGIN) + self.skin

    @property
    def contact(self):
        """The `contact.ContactModel` these switches name (slots filled by name)."""
        return _contact_model(self.normal, self.friction, self.tangential_damping, self.rolling, self.twisting,
                              self.limit_damping, self.contact_edges)

    def replace(self, **changes) -> "Scene":
        return dataclasses.replace(self, **changes)
