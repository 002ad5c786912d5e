"""The contact model: fixed slots of sub-models, chosen statically, evaluated in order
(after LAMMPS's GranularModel): normal -> damping -> (clamp) -> tangential -> rolling,
twisting. An empty slot is None: no code, no parameters, no history.

Each stage hands the next what it needs explicitly (the normal force and prefactor);
stateful sub-models own consecutive components of the contact history (`history_slices`),
which the engine stores as one (N, K, H) array per contact list and carries across list
rebuilds without knowing what it holds.
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax.numpy as jnp

from .damping import ViscoelasticDamping
from .edges import impulse_window
from .normal import HertzNormal, HookeNormal
from .rolling import SDSRolling
from .twisting import MarshallTwisting, SDSTwisting

NORMAL = {"hooke": HookeNormal(), "hertz": HertzNormal(), "hertz_lammps": HertzNormal(lammps=True)}
ROLLING = {"sds": SDSRolling()}
TWISTING = {"sds": SDSTwisting(), "marshall": MarshallTwisting()}
EDGES = ("sampled", "window")
HISTORY_SLOTS = ("tangential", "rolling", "twisting")


@dataclasses.dataclass(frozen=True)
class ContactModel:
    """Sub-models per slot (static, hashable) and the options of the whole law:
    limit_damping (clamp F_n >= 0, LAMMPS's option) and edges (`edges` module)."""

    normal: object
    damping: object = ViscoelasticDamping()
    tangential: Optional[object] = None
    rolling: Optional[object] = None
    twisting: Optional[object] = None
    limit_damping: bool = False
    edges: str = "sampled"

    def __post_init__(self):
        if self.edges not in EDGES:
            raise ValueError(f"contact edges must be one of {EDGES}, got {self.edges!r}")
        for slot in ("rolling", "twisting"):
            if getattr(self, slot) is not None and self.tangential is None:
                raise ValueError(f"{slot} resistance needs friction (a tangential sub-model and rotating grains)")

    @property
    def history_size(self) -> int:
        """History components per contact (0: stateless)."""
        return sum(getattr(self, s).history_size for s in HISTORY_SLOTS if getattr(self, s) is not None)

    def history_slices(self) -> dict:
        """slot -> slice of its components in the contact history."""
        out, start = {}, 0
        for s in HISTORY_SLOTS:
            sub = getattr(self, s)
            if sub is not None:
                out[s] = slice(start, start + sub.history_size)
                start += sub.history_size
        return out

    @property
    def parameters(self) -> tuple:
        """Every material parameter the filled slots declare."""
        subs = (self.normal, self.damping, self.tangential, self.rolling, self.twisting)
        return tuple(p for s in subs if s is not None for p in s.parameters)

    @property
    def spins(self) -> bool:
        """Whether a sub-model reads the relative spin w_i - w_j."""
        return self.rolling is not None or self.twisting is not None


class ContactOut(NamedTuple):
    """On grain i from its partner: f_n (scalar along the normal, + repulsive, mg),
    f_t (vector, or None), torque from rolling and twisting (vector, mg d, or None; the
    tangential force's torque -R_i n x f_t is the caller's), history (tuple of the
    model's history components after this step, or None). Weighted by the impulse
    window; zero where there is no contact."""

    f_n: jnp.ndarray
    f_t: Optional[tuple]
    torque: Optional[tuple]
    history: Optional[tuple]


def evaluate(model: ContactModel, params, geom, rel, history) -> ContactOut:
    """The contact law of every slot in order, on component arrays of any shape.

    Args:
      params: `Params` (the groups of the filled slots).  geom: `Geometry`.
      rel: `Relative`.  history: tuple of the model's history components before this
        step (None when the model has none).
    """
    dt = params.dt
    near, phi, overlap = impulse_window(model.edges, geom.overlap, rel.v_n, dt, geom.near)
    pref = model.normal.prefactor(overlap, near, geom.r_eff)
    f_n = params.normal.k_n * overlap - model.damping.term(params.normal, geom.m_eff, rel.v_n)
    if pref is not None:
        f_n = pref * f_n
    if model.limit_damping:
        f_n = jnp.maximum(f_n, 0.0)
    f_n = jnp.where(near, f_n, 0.0)  # the law's force; the impulse weight phi comes last
    if model.tangential is None:
        return ContactOut(phi * f_n, None, None, None)
    parts = {s: history[sl] for s, sl in model.history_slices().items()}
    f_t, s, f_n = model.tangential.force(params, geom, rel.slip_step, rel.slip_damp, parts["tangential"], f_n,
                                         pref, phi, dt, model.edges, rel.v_n)
    new, torque = list(s), None
    for slot in ("rolling", "twisting"):
        sub = getattr(model, slot)
        if sub is not None:
            t, h = sub.torque(params, geom, rel.spin_step, rel.spin_damp, parts[slot], f_n, phi, dt, model.edges,
                              rel.v_n)
            torque = t if torque is None else tuple(a + b for a, b in zip(torque, t))
            new.extend(h)
    return ContactOut(phi * f_n, f_t, torque, tuple(new))


def stored_energy(model: ContactModel, params, geom, history):
    """Elastic energy stored in each contact (mg d): the normal spring's plus the
    tangential, rolling and twisting springs' (`energy` of each filled slot), zero where
    there is no contact. Same arguments as `evaluate` (no relative velocities)."""
    overlap = jnp.where(geom.contact, geom.overlap, 0.0)
    e = model.normal.energy(params.normal.k_n, overlap, geom.r_eff)
    if model.tangential is not None:
        parts = {s: history[sl] for s, sl in model.history_slices().items()}
        e = e + model.tangential.energy(params, model.normal.prefactor(overlap, geom.contact, geom.r_eff),
                                        parts["tangential"])
        for slot in ("rolling", "twisting"):
            sub = getattr(model, slot)
            if sub is not None:
                e = e + sub.energy(params, geom, parts[slot])
    return jnp.where(geom.contact, e, 0.0)
