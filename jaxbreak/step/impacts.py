"""Wall-impact statistics (what Rocky and EDEM call collision statistics), inside the step.

An impact on wall w is the start of a particle-wall contact: the pair (i, w) did not touch
in the previous step's wall stage and touches now (depth > 0).  Each impact is counted
once, with the energy ``½ m_i v_n²`` [J], v_n the approach speed of the contact point along
the wall normal at the first touching step (relative to a moving wall), into a histogram
of ``cfg.impact_edges`` per wall (one bin below the first edge, one above the last); the
tangential energy ``½ m_i v_t²`` (v_t the contact point's sliding speed then) into a second
histogram of the same edges, and the normal specific energy ``v_n²/2`` [J/kg] (the
paper's Eq. 6) into one of ``cfg.impact_specific_edges``.
Breakage events are attributed to the wall of the breaking particle's last impact (a
fragment keeps its parent's slot for fragment 0 only; the other fragments start with no
wall, so a later breakage of theirs counts under "none" until they hit a wall).
Fragments and inserted particles start with no contact: their first wall contact counts.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["impact_update", "attribute_breakage"]


def impact_update(cfg, state, touching, speed, tangential_speed):
    """Count the contacts that start in this step.

    Args:
      touching: (C, W) bool particle-wall contact now (alive particles only).
      speed: (C, W) approach speed at the contact point [m/s] (> 0 approaching).
      tangential_speed: (C, W) sliding speed of the contact point along the wall [m/s].
    """
    imp = state.impacts
    C, W = touching.shape
    touching = touching & state.alive[:, None]
    start = touching & ~imp.touching
    walls = jnp.arange(W, dtype=jnp.int32)[None, :]

    def binned(hist, values, edges):
        nb = hist.shape[1]
        b = jnp.searchsorted(jnp.asarray(edges, values.dtype), values, side="right").astype(jnp.int32)  # 0 .. NB + 1
        cell = jnp.where(start, walls * nb + b, W * nb).reshape(-1)
        return hist.reshape(-1).at[cell].add(1, mode="drop").reshape(W, nb)

    def counted(imp):
        v = jnp.maximum(speed, 0)
        specific = 0.5 * v * v                                                   # [J/kg]
        energy = state.mass[:, None] * specific
        energy_t = 0.5 * state.mass[:, None] * tangential_speed * tangential_speed
        any_start = jnp.any(start, axis=1)
        first = jnp.argmax(start, axis=1).astype(jnp.int32)
        return dataclasses.replace(
            imp, histogram=binned(imp.histogram, energy, cfg.impact_edges),
            histogram_tangential=binned(imp.histogram_tangential, energy_t, cfg.impact_edges),
            histogram_specific=binned(imp.histogram_specific, specific, cfg.impact_specific_edges),
            n_impacts=imp.n_impacts + jnp.sum(start, axis=0, dtype=jnp.int32),
            energy_sum=imp.energy_sum + jnp.sum(jnp.where(start, energy, 0), axis=0),
            last_wall=jnp.where(any_start, first, imp.last_wall))

    # impacts start in few steps (440 in the 120 000 of the default chute): the binning
    # only in those (the same counts either way; vmapped replicates run both branches)
    imp = jax.lax.cond(jnp.any(start), counted, lambda imp: imp, imp)
    return state.replace(impacts=dataclasses.replace(imp, touching=touching))


def attribute_breakage(before, after):
    """After the breakage stage: count each breakage event (a parent slot alive before and
    after whose level changed) at the wall of the parent's last impact; slots that became
    alive (fragments) start with no wall and no contact."""
    imp = after.impacts
    W = imp.n_impacts.shape[0]
    broke = before.alive & after.alive & (after.level != before.level)
    wall = jnp.where(imp.last_wall >= 0, imp.last_wall, W)
    breakage = imp.breakage + jnp.zeros(W + 1, jnp.int32).at[wall].add(broke.astype(jnp.int32))
    new = after.alive & ~before.alive
    return after.replace(impacts=dataclasses.replace(
        imp, breakage=breakage, last_wall=jnp.where(new, -1, imp.last_wall),
        touching=imp.touching & ~new[:, None]))
