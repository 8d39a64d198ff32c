"""Frozen dataclasses registered as JAX PyTrees: array fields are leaves, fields marked
`static()` are part of the tree structure (changing them recompiles)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp


def static(**kwargs):
    """A dataclass field that JAX treats as static metadata."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Makes `cls` a frozen dataclass and registers it with jax.tree_util."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static")]
    meta = [f.name for f in fields if f.metadata.get("static")]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    cls.replace = lambda self, **kw: dataclasses.replace(self, **kw)
    return cls


def placed_abstract(tree, sharding: jax.sharding.Sharding):
    """The PyTree with every array leaf replaced by an abstract value of its shape and
    dtype placed on `sharding` (other leaves kept): what a program is lowered with for
    devices that need not be present, e.g. a GPU described by
    `jax.experimental.topologies.get_topology_desc` on a machine without one."""
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x), x.dtype, sharding=sharding)
        if hasattr(x, "dtype") else x, tree)
