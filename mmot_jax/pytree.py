"""Frozen dataclasses registered as JAX pytrees (the role of ``flax.struct``, without importing flax).

The tracker core's state and inputs are pytrees of padded arrays.  ``flax.struct`` would do, but
importing flax costs ~0.4 s of every command's start-up, and only the learned modules need flax.

    @pytree.dataclass
    class State:
        x: jax.Array                                  # a leaf: traced, vmapped, donated
        size: int = pytree.field(static=True, default=3)  # static: part of the tree's structure
"""

from __future__ import annotations

import ast
import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def field(*, static: bool = False, **kwargs: Any) -> Any:
    """``dataclasses.field``; ``static=True`` keeps the value out of the leaves (hashable, compared)."""
    return dataclasses.field(metadata={"static": static}, **kwargs)


def _replace(self: T, **changes: Any) -> T:
    return dataclasses.replace(self, **changes)


def dataclass(cls: type[T]) -> type[T]:
    """A frozen dataclass whose non-static fields are the pytree's children, in declaration order;
    ``obj.replace(**changes)`` is ``dataclasses.replace``."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    cls.replace = _replace
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    cls = jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    # so that jax.export can write the class into a program's calling convention (program_cache);
    # static values are Python literals (ints, strings, tuples), written with repr
    jax.export.register_pytree_node_serialization(
        cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}",
        serialize_auxdata=lambda aux: repr(tuple(aux)).encode(),
        deserialize_auxdata=lambda raw: ast.literal_eval(raw.decode()),
        from_children=lambda aux, children: cls(**dict(zip(data, children, strict=True)),
                                                **dict(zip(meta, aux, strict=True))),
    )
    return cls
