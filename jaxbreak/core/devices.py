"""Batches across devices: the leading (batch) axis of a pytree sharded over the visible
devices with ``jax.sharding`` (a 1-D :class:`~jax.sharding.Mesh` named ``"batch"`` and a
:class:`~jax.sharding.NamedSharding` of the leading axis).

Replicates of an impact test, orientations of a drop test and the drops of a simulated
force-law calibration are independent members of one vmapped batch.  A batch of ``R``
members on ``D`` devices is padded to ``ceil(R / D) * D`` members with copies of the last
member, placed so that each device holds ``ceil(R / D)`` consecutive members, run by the
same jitted function (XLA's SPMD partitioner splits it, no communication: members do not
interact), and the padding is cut from the results (:meth:`BatchSharding.unpad`).

Nothing a member computes depends on the other members or on how many share a device
(per-member keys, no reductions over the batch axis), so the results equal the
single-device run bit for bit (``tests/runner/test_devices.py``) — provided XLA lowers a
member's operations the same whatever the batch size.  On CPU it does not by default: XLA
hands large enough reductions (a few thousand elements, so 8 members but not 2) to YNNPACK,
whose summation order differs from the plain loop's.  Batched runs are therefore compiled
with :func:`batch_compiler_options` (YNNPACK fusions off), on one device and on many.

Devices: by default all of ``jax.devices()`` (every host's devices after
``jax.distributed.initialize``, see ``docs/parallel.md``), but never more than there are
members; ``devices=N`` limits it to the first ``N``.  With one device nothing is placed
(the plain single-device run).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["BATCH_AXIS", "check_devices", "visible_devices", "BatchSharding", "batch_sharding",
           "batch_compiler_options"]

#: the mesh axis name of the batch
BATCH_AXIS = "batch"


def check_devices(devices, name: str = "devices") -> int | None:
    """None (all visible devices) or an integer >= 1, else a ValueError naming ``name``."""
    if devices is None:
        return None
    if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
        raise ValueError(f"{name} must be a positive integer (or None: all visible devices), got {devices!r}")
    return int(devices)


def visible_devices(devices: int | None = None, name: str = "devices") -> list:
    """The first ``devices`` of ``jax.devices()`` (all of them for None); more than are
    visible is a ValueError naming ``name`` and what is visible."""
    n = check_devices(devices, name)
    avail = jax.devices()
    if n is None:
        return list(avail)
    if n > len(avail):
        raise ValueError(f"{name} ({n}) is more than the {len(avail)} visible {avail[0].platform} device(s) "
                         f"(on CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N before starting)")
    return list(avail[:n])


@dataclasses.dataclass(frozen=True)
class BatchSharding:
    """How a batch of ``size`` members is laid out over ``devices``.

    Attributes:
      size: members of the batch (R, unpadded).
      devices: the devices used (D = ``n_devices``).
    """

    size: int
    devices: tuple

    @property
    def n_devices(self) -> int:
        return len(self.devices)

    @property
    def padded(self) -> int:
        """Members after padding: ``ceil(R / D) * D``."""
        return math.ceil(self.size / self.n_devices) * self.n_devices

    @property
    def mesh(self):
        return jax.sharding.Mesh(np.asarray(self.devices), (BATCH_AXIS,))

    @property
    def sharding(self):
        """The leading axis over the mesh, every other axis whole."""
        return jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec(BATCH_AXIS))

    def pad(self, tree):
        """Every leaf's leading axis (length R) padded to :attr:`padded` with copies of the
        last member (padding members are real, finite runs: no special values)."""
        extra = self.padded - self.size
        if extra == 0:
            return tree

        def one(x):
            if x.shape[0] != self.size:
                raise ValueError(f"batch leaves must have {self.size} members on axis 0, got shape {x.shape}")
            return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)], axis=0)

        return jax.tree_util.tree_map(one, tree)

    def put(self, tree):
        """Place a padded batch: device d holds members ``d*R/D ... (d+1)*R/D - 1`` (a no-op
        for leaves already placed so, and for one device).  Over several processes
        (``jax.distributed``) every process passes the same whole batch and places its own
        devices' members."""
        if self.n_devices == 1:
            return tree
        sharding = self.sharding
        if sharding.is_fully_addressable:
            return jax.device_put(tree, sharding)

        def one(x):
            if isinstance(x, jax.Array) and x.sharding == sharding:
                return x
            host = np.asarray(x)
            return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

        return jax.tree_util.tree_map(one, tree)

    def fetch(self, tree):
        """The batch readable on this host: unchanged on one process; over several, every
        leaf gathered from all processes into a numpy array (the runner checks error bits,
        grows capacities and keeps records on the host between chunks)."""
        if self.n_devices == 1 or self.sharding.is_fully_addressable:
            return tree
        from jax.experimental import multihost_utils

        return jax.tree_util.tree_map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True))
                                      if isinstance(x, jax.Array) and not x.is_fully_addressable else x, tree)

    def shard(self, tree):
        """:meth:`pad` then :meth:`put`."""
        return self.put(self.pad(tree))

    def unpad(self, tree, axis: int = 0):
        """Cut the padding members from ``axis`` of every leaf (numpy or jax arrays)."""
        if self.padded == self.size:
            return tree
        index = (slice(None),) * axis + (slice(0, self.size),)
        return jax.tree_util.tree_map(lambda x: x[index], tree)


def batch_compiler_options(platform: str | None = None) -> dict | None:
    """XLA options of a batched run's compile (``Lowered.compile(options)``), so that no
    member's result depends on the batch size: on CPU the YNNPACK fusions are switched off
    (their reductions sum in another order once an array is large, so 8 members on one
    device and 2 on each of 4 would differ in the last bits).  None on other platforms."""
    platform = jax.default_backend() if platform is None else platform
    return {"xla_cpu_experimental_ynn_fusion_type": ""} if platform == "cpu" else None


def batch_sharding(size: int, devices: int | None = None, name: str = "devices") -> BatchSharding:
    """The layout of a batch of ``size`` members over the first ``devices`` visible devices
    (all for None), never more devices than members."""
    if isinstance(size, bool) or int(size) != size or size < 1:
        raise ValueError(f"batch size must be a positive integer, got {size!r}")
    devs = visible_devices(devices, name)
    return BatchSharding(int(size), tuple(devs[:int(size)]))
