"""The step, composed at trace time from the scene's effects: one named stage per line.

One step (leapfrog / symplectic Euler, as LIGGGHTS' velocity Verlet with one force call):

0. moving walls placed at time t_n (if any moves)
1. geometry of the particles at x_n (rotations, world vertices)
2. broad phase: rebuild the contact lists if a particle moved more than skin/2 (if declared)
3. contact forces and torques at (x_n, v_{n-1/2}): walls, then particle pairs
4. gravity
5. kick and drift: v_{n+1/2} = v_{n-1/2} + F/m Δt, L += τ Δt, x_{n+1} = x_n + v Δt, rotation
6. breakage (if declared, paper §5)
7. outlet, then feed (if declared: particles leave / enter the scene, :mod:`jaxbreak.step.flow`)
8. checks (sticky error bits)

Each stage is switched on or off at trace time by :class:`~jaxbreak.world.scene.Effects`
(static), so a scene pays only for what it declares.  Contact stages share one signature,
``stage(cfg, params, state, geo, pairs, forces) -> (forces, state, pairs)``.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from jaxbreak.breakage.stage import breakage_stage
from jaxbreak.broadphase.contact_lists import broad_phase
from jaxbreak.step.checks import check_stage
from jaxbreak.step.contacts import ContactSelection
from jaxbreak.step.flow import feed_stage, outlet_stage
from jaxbreak.step.forces import Forces, particle_geometry
from jaxbreak.step.impacts import attribute_breakage
from jaxbreak.step.integrate import gravity_stage, integrate_stage
from jaxbreak.step.pairs import pair_stage
from jaxbreak.step.walls import wall_stage
from jaxbreak.world.walls import walls_at

__all__ = ["make_step"]


def make_step(cfg, contacts: ContactSelection | None = None) -> Callable:
    """``step(params, state, pairs) -> (state, pairs, n_contacts)`` containing only the
    stages of ``cfg.effects`` (``cfg`` a :class:`~jaxbreak.world.scene.StepConfig`;
    ``pairs`` the :class:`~jaxbreak.broadphase.contact_lists.PairState`, None without
    particle contacts).

    ``contacts`` (static :class:`~jaxbreak.step.contacts.ContactSelection`): the step
    returns a fourth value, the selected particles' contacts of this step
    ``{"wall": {...}, "pair": {...}}`` (the kinds the scene has; fields in
    :mod:`jaxbreak.step.contacts`), evaluated at the step's start (x_n, v_{n-1/2}).

    ``breakable`` (keyword, (C,) bool or None): the slots breakage may replace this step
    (None: all; :func:`jaxbreak.breakage.stage.breakage_stage`)."""
    e = cfg.effects

    def step(params, state, pairs=None, *, breakable=None):
        if params.walls is not None:   # moving walls at t_n (walls_at traces nothing without them)
            params = dataclasses.replace(params, walls=walls_at(params.walls, state.time))
        # each stage in a named scope: profiles (jax.profiler) and HLO op names say which stage
        with jax.named_scope("geometry"):
            geo = particle_geometry(cfg, params, state)
            forces = Forces.zeros(state)
        if e.particle_contact:
            with jax.named_scope("broad_phase"):
                pairs = broad_phase(cfg, params, state, geo, pairs)
        if e.walls and cfg.n_walls:
            with jax.named_scope("walls"):
                forces, state, pairs = wall_stage(cfg, params, state, geo, pairs, forces, contacts)
        if e.particle_contact:
            with jax.named_scope("pairs"):
                forces, state, pairs = pair_stage(cfg, params, state, geo, pairs, forces, contacts)
        if e.gravity:
            forces = gravity_stage(cfg, params, state, forces)
        with jax.named_scope("integrate"):
            state = integrate_stage(cfg, state, forces)
        if e.breakage:
            with jax.named_scope("breakage"):
                before, state = state, breakage_stage(cfg, params, state, breakable)
                if e.impacts:
                    state = attribute_breakage(before, state)
        if e.outlet:
            state = outlet_stage(cfg, params, state)
        if e.feed:
            with jax.named_scope("feed"):
                state = feed_stage(cfg, params, state)
        with jax.named_scope("checks"):
            state = check_stage(cfg, state)
        state = state.replace(step=state.step + 1, time=state.time + jnp.asarray(cfg.dt, state.dtype))
        if contacts is not None:
            return state, pairs, forces.n_contacts, forces.contacts or {}
        return state, pairs, forces.n_contacts

    return step
