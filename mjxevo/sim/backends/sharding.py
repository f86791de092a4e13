"""Spreading the batch axis over every local accelerator (jax.sharding).

Bodies (x runs) of a batch are independent, so the rollout and the learner's state are
sharded along their leading axis with a 1-D ``NamedSharding``; XLA partitions the vmapped
computation and each device simulates its slice.  Nothing else changes: per-body results
are computed by the same arithmetic on any number of devices.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def local_devices(limit: int | None = None) -> list:
    devices = jax.local_devices()
    if limit is not None:
        if not 1 <= limit <= len(devices):
            raise ValueError(f"--devices {limit}: allowed 1..{len(devices)} on this machine")
        devices = devices[:limit]
    return devices


def batch_sharding(devices: list) -> NamedSharding | None:
    """Sharding of a leading batch axis over ``devices``; None for a single device."""
    if len(devices) <= 1:
        return None
    return NamedSharding(Mesh(np.asarray(devices), ("batch",)), PartitionSpec("batch"))


def round_up_batch(batch_size: int, devices: list) -> int:
    """A batch size every device gets an equal share of."""
    n = max(1, len(devices))
    return -(-batch_size // n) * n


def put_batched(tree, sharding: NamedSharding | None):
    """device_put every array leaf (leading axis = batch) with the batch sharding."""
    if sharding is None:
        return jax.tree.map(jax.numpy.asarray, tree)
    return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


def put_replicated(tree, sharding: NamedSharding | None):
    """device_put every leaf whole onto every device of the batch mesh (shared inputs)."""
    if sharding is None:
        return tree
    full = NamedSharding(sharding.mesh, PartitionSpec())
    return jax.tree.map(lambda x: jax.device_put(x, full), tree)
