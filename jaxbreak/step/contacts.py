"""Per-contact output of chosen particles: what the contact stages computed, contact by
contact, so that forces can be checked directly (and impact statistics built on them).

A :class:`ContactSelection` (static: particle slots and the pair-contact capacity) switches
the output on at trace time: :func:`jaxbreak.step.make_step` then passes it to the wall and
pair stages, which hand back, besides the per-particle sums, the contacts of the selected
particles in fixed-size arrays (S selected particles):

``wall`` — one entry per selected particle and wall (W = planes, then mesh patches), (S, W, ...)
``pair`` — up to ``max_pairs`` touching pair contacts per selected particle, (S, M, ...)

with the fields (each seen from the selected particle, the contact's body "B"):

  touching (bool), overlap [m] (> 0 where touching, else 0), normal (3,) unit, from the
  wall / partner into the particle, point (3,) [m], normal_force F_n [N] (signed: a Hooke
  dashpot may pull), force (3,) [N] total contact force on the particle, tangential_force
  (3,) [N] its part in the tangent plane, relative_velocity (3,) [m/s] of the particle's
  contact point minus the wall's / partner's; ``pair`` also ``partner`` (int32, C = none).

Entries that do not touch are zero.  More touching pair contacts than ``max_pairs`` set the
fatal ``RECORD_OVERFLOW`` bit (the runner raises): a contact is never left out silently.
The record function :func:`contact_record` exposes this to ``runner.simulate(record=...)``
and ``run_steps(record=...)``.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from jaxbreak.core.compaction import compact_mask
from jaxbreak.core.errors import ErrorCode
from jaxbreak.core.quaternion import dot3

__all__ = ["ContactSelection", "FIELDS", "wall_contacts", "pair_contacts_of", "empty_wall_contacts", "flat_response",
           "ContactRecord", "contact_record"]

#: the fields of every contact entry (and their trailing shapes)
FIELDS = {"touching": (), "overlap": (), "normal": (3,), "point": (3,), "normal_force": (),
          "force": (3,), "tangential_force": (3,), "relative_velocity": (3,)}


@dataclasses.dataclass(frozen=True)
class ContactSelection:
    """Static: the particle slots whose contacts are output, and the pair-contact capacity."""

    particles: tuple
    max_pairs: int = 8

    def __post_init__(self):
        parts = tuple(int(p) for p in self.particles)
        if not parts or min(parts) < 0 or len(set(parts)) != len(parts):
            raise ValueError(f"particles must be distinct particle slots >= 0, got {self.particles!r}")
        if isinstance(self.max_pairs, bool) or int(self.max_pairs) != self.max_pairs or self.max_pairs < 1:
            raise ValueError(f"max_pairs must be an integer >= 1, got {self.max_pairs!r}")
        object.__setattr__(self, "particles", parts)
        object.__setattr__(self, "max_pairs", int(self.max_pairs))

    def slot_of(self, n: int):
        """(n + 1,) int32: selected slot s of each particle index (S where not selected;
        index n, the list padding, is never selected)."""
        S = len(self.particles)
        table = jnp.full((n + 1,), S, jnp.int32)
        idx = jnp.asarray([p if p < n else n for p in self.particles], jnp.int32)
        return table.at[idx].set(jnp.arange(S, dtype=jnp.int32), mode="drop").at[n].set(S)


def _entry(r, sign=None):
    """The fields of contacts ``r`` (a :class:`~jaxbreak.physics.response.Response`) seen
    from body B, or from A where ``sign`` is -1."""
    touching = r.touching
    n, f, v = r.normal, r.force, r.v_rel
    if sign is not None:
        s = sign.astype(f.dtype)[..., None]
        n, f, v = n * s, f * s, v * s
    fn = dot3(f, n)
    on = touching[..., None]
    return {"touching": touching, "overlap": jnp.where(touching, r.depth, 0),
            "normal": jnp.where(on, n, 0), "point": jnp.where(on, r.point, 0),
            "normal_force": jnp.where(touching, r.normal_force, 0), "force": jnp.where(on, f, 0),
            "tangential_force": jnp.where(on, f - fn[..., None] * n, 0), "relative_velocity": jnp.where(on, v, 0)}


def empty_wall_contacts(select: ContactSelection, n_walls: int, dtype):
    S = len(select.particles)
    return {k: jnp.zeros((S, n_walls) + shape, bool if k == "touching" else dtype) for k, shape in FIELDS.items()}


def wall_contacts(select: ContactSelection, particle, wall, r, n_particles: int, n_walls: int, acc=None):
    """Scatter the wall contacts of a flat entry list (``particle`` (E,), ``wall`` (E,)
    indices, ``r`` their response) into the (S, W, ...) arrays ``acc`` (entries are
    disjoint: each (particle, wall) once)."""
    if acc is None:
        acc = empty_wall_contacts(select, n_walls, r.force.dtype)
    s = select.slot_of(n_particles)[particle]
    entry = _entry(r)
    return {k: acc[k].at[s, wall].set(entry[k], mode="drop") for k in FIELDS}


def flat_response(r):
    """``r`` with its leading (C, Q) contact axes flattened to (C * Q,)."""
    lead = r.depth.shape
    n = int(r.depth.size)
    return type(r)(**{f.name: (None if getattr(r, f.name) is None else
                               getattr(r, f.name).reshape((n,) + getattr(r, f.name).shape[len(lead):]))
                      for f in dataclasses.fields(r)})


def pair_contacts_of(select: ContactSelection, i, j, r, n_particles: int):
    """The touching pair contacts of each selected particle, compacted to ``max_pairs``.

    ``i``, ``j`` (E,) the pair entries (A, B; C = padding), ``r`` their response.  Returns
    (fields (S, M, ...) with ``partner``, overflow bits (int32 scalar))."""
    M = select.max_pairs
    E = i.shape[0]
    out = {k: [] for k in list(FIELDS) + ["partner"]}
    bits = jnp.zeros((), jnp.int32)
    for p in select.particles:
        as_b, as_a = r.touching & (j == p), r.touching & (i == p)
        slots, count = compact_mask((as_b | as_a)[:, None], M)
        bits = bits | jnp.where(count > M, ErrorCode.RECORD_OVERFLOW, 0).astype(jnp.int32)
        ok = slots < E
        k = jnp.where(ok, slots, 0)
        sign = jnp.where(as_b[k], 1, -1)
        sub = type(r)(**{f.name: (None if getattr(r, f.name) is None else getattr(r, f.name)[k])
                         for f in dataclasses.fields(r)})
        sub = dataclasses.replace(sub, touching=sub.touching & ok)
        entry = _entry(sub, sign)
        for name in FIELDS:
            out[name].append(entry[name])
        out["partner"].append(jnp.where(ok, jnp.where(as_b[k], i[k], j[k]), n_particles).astype(jnp.int32))
    return {name: jnp.stack(v) for name, v in out.items()}, bits


@dataclasses.dataclass(frozen=True)
class ContactRecord:
    """A runner record function that sees the contacts (see :func:`contact_record`)."""

    contact_selection: ContactSelection
    also: object = None     # a plain record function whose values are kept too

    def __call__(self, state, n_contacts, params=None, contacts=None):
        if contacts is None:
            raise ValueError("contact_record is a record function for runner.simulate / run_steps "
                             "(they hand it the step's contacts)")
        extra = {} if self.also is None else dict(self.also(state, n_contacts, params))
        return {**extra, "time": state.time,
                "n_contacts": n_contacts[jnp.asarray(self.contact_selection.particles)], **contacts}


def contact_record(particles, max_pairs: int = 8, also=None) -> ContactRecord:
    """Record function (``simulate(record=contact_record(particles=[0, 3]))``) keeping, per
    step, the contacts of the particle slots ``particles`` (S of them): ``time`` [s],
    ``n_contacts`` (S,), ``wall`` (fields (S, W, ...)) when the scene has walls and ``pair``
    (fields (S, max_pairs, ...) and ``partner``) when it has particle contacts, the fields
    described in :mod:`jaxbreak.step.contacts`.  Each step's contacts are those whose forces
    moved the particles in that step.  A particle with more than ``max_pairs`` touching pair
    contacts makes the run fail (``RECORD_OVERFLOW``), never leaves one out silently."""
    if isinstance(particles, (int,)):
        particles = (particles,)
    try:
        particles = tuple(particles)
    except TypeError:
        raise ValueError(f"particles must be a sequence of particle slots, got {particles!r}") from None
    return ContactRecord(ContactSelection(particles, max_pairs), also)
