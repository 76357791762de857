"""End-of-step checks: sticky error bits for non-finite values and escaped particles."""
from __future__ import annotations

import jax.numpy as jnp

from jaxbreak.core.errors import ErrorCode

__all__ = ["check_stage"]


def check_stage(cfg, state):
    bad = ~(jnp.all(jnp.isfinite(state.position)) & jnp.all(jnp.isfinite(state.velocity))
            & jnp.all(jnp.isfinite(state.angular_velocity)))
    errors = state.errors | jnp.where(bad, ErrorCode.NAN, 0).astype(jnp.int32)
    if cfg.domain_lower is not None:
        lo = jnp.asarray(cfg.domain_lower, state.dtype)
        hi = jnp.asarray(cfg.domain_upper, state.dtype)
        out = state.alive & jnp.any((state.position < lo) | (state.position > hi), axis=-1)
        errors = errors | jnp.where(jnp.any(out), ErrorCode.ESCAPED, 0).astype(jnp.int32)
    return state.replace(errors=errors)
