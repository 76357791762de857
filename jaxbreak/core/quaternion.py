"""Unit quaternions ``q = (w, x, y, z)`` rotating body-frame vectors into the world frame."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["multiply", "dot3", "matvec", "matvec_t", "rotate", "rotate_inverse", "to_matrix", "from_axis_angle", "normalize",
           "from_matrix_np", "random_np"]


def multiply(p, q):
    """Hamilton product ``p ⊗ q`` of (..., 4) quaternions (apply q first, then p)."""
    pw, px, py, pz = jnp.moveaxis(p, -1, 0)
    qw, qx, qy, qz = jnp.moveaxis(q, -1, 0)
    return jnp.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


def to_matrix(q):
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices (body -> world)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def dot3(a, b):
    """(..., 3) · (..., 3) -> (...), written out (see :func:`matvec`)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def matvec(m, v):
    """``m @ v`` for (..., 3, 3) and (..., 3), written out element by element.

    Not an ``einsum``: XLA lowers small batched contractions differently for different
    batch sizes (loop order, fused multiply-adds), so a result would depend in its last
    bits on how many slots the state has.  Written out, every slot gets exactly the same
    operations whatever the capacity — which makes a run that grows its capacity equal
    bit for bit to one that had it from the start.
    """
    return m[..., :, 0] * v[..., None, 0] + m[..., :, 1] * v[..., None, 1] + m[..., :, 2] * v[..., None, 2]


def matvec_t(m, v):
    """``m.T @ v`` for (..., 3, 3) and (..., 3) (see :func:`matvec`)."""
    return m[..., 0, :] * v[..., 0, None] + m[..., 1, :] * v[..., 1, None] + m[..., 2, :] * v[..., 2, None]


def rotate(q, v):
    """Rotate body-frame vectors ``v`` (..., 3) into the world frame."""
    return matvec(to_matrix(q), v)


def rotate_inverse(q, v):
    """Rotate world-frame vectors ``v`` (..., 3) into the body frame."""
    return matvec_t(to_matrix(q), v)


def from_axis_angle(axis, angle):
    """Quaternion of a rotation by ``angle`` [rad] (...) about unit ``axis`` (..., 3)."""
    half = 0.5 * angle
    return jnp.concatenate([jnp.cos(half)[..., None], jnp.sin(half)[..., None] * axis], axis=-1)


def normalize(q):
    """Renormalise (..., 4) quaternions (guards against drift; never divides by zero)."""
    # the sum written out (a reduction's order can depend on the array's size, see matvec)
    norm = jnp.sqrt(q[..., 0:1] * q[..., 0:1] + q[..., 1:2] * q[..., 1:2] + q[..., 2:3] * q[..., 2:3]
                    + q[..., 3:4] * q[..., 3:4])
    return q / jnp.where(norm > 0, norm, 1)


def from_matrix_np(rotation) -> np.ndarray:
    """(3, 3) rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (host side).

    Same convention as :func:`to_matrix`: ``to_matrix(q) == rotation``.
    """
    m = np.asarray(rotation, np.float64)
    if m.shape != (3, 3):
        raise ValueError(f"rotation must be a (3, 3) matrix, got shape {m.shape}")
    # Shepperd: pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 for a stable square root
    t = np.array([1 + m[0, 0] + m[1, 1] + m[2, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2],
                  1 - m[0, 0] + m[1, 1] - m[2, 2], 1 - m[0, 0] - m[1, 1] + m[2, 2]])
    k = int(np.argmax(t))
    r = 0.5 * np.sqrt(max(t[k], 0.0))
    if k == 0:
        q = [r, (m[2, 1] - m[1, 2]) / (4 * r), (m[0, 2] - m[2, 0]) / (4 * r), (m[1, 0] - m[0, 1]) / (4 * r)]
    elif k == 1:
        q = [(m[2, 1] - m[1, 2]) / (4 * r), r, (m[0, 1] + m[1, 0]) / (4 * r), (m[0, 2] + m[2, 0]) / (4 * r)]
    elif k == 2:
        q = [(m[0, 2] - m[2, 0]) / (4 * r), (m[0, 1] + m[1, 0]) / (4 * r), r, (m[1, 2] + m[2, 1]) / (4 * r)]
    else:
        q = [(m[1, 0] - m[0, 1]) / (4 * r), (m[0, 2] + m[2, 0]) / (4 * r), (m[1, 2] + m[2, 1]) / (4 * r), r]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def random_np(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 4) uniformly distributed random unit quaternions (Shoemake)."""
    u1, u2, u3 = rng.random((3, n))
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    return np.stack([a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2),
                     b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)], axis=1)[:, [1, 0, 2, 3]]
