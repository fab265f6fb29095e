"""Orbax checkpoints of a runner-state pytree plus JSON metadata, in numbered steps.

Use: ``save(dir, step, state, meta)`` then ``state, meta = restore(dir, like=state_template)``
(``latest_step(dir)`` says which step that is).

Each step directory holds three orbax items: ``state`` (the leaves as a flat dict of arrays),
``meta`` (the caller's JSON) and ``layout`` (one record per leaf: its tree path, shape, dtype
and, for typed PRNG keys, the key implementation). Typed keys (``jax.random.key``) are saved
as their raw ``key_data`` and rewrapped on restore, so restores are bitwise exact for every
leaf. Orbax writes each step into a temporary directory and renames it when complete, so a
step cut short by a kill is never listed by :func:`latest_step` (and is cleaned up by the
next :func:`save`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

__all__ = ["latest_step", "all_steps", "save", "restore", "CheckpointError"]

_ITEMS = ("state", "meta", "layout")


class CheckpointError(ValueError):
    """A checkpoint does not match what the caller asked for (template, step)."""


def _is_key(x: Any) -> bool:
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)


def _names(paths: list[str]) -> list[str]:
    """Filesystem-safe, unique orbax names for the leaves (the real paths live in the layout)."""
    names, seen = [], set()
    for i, p in enumerate(paths):
        n = re.sub(r"[^A-Za-z0-9_]+", "_", p).strip("_") or "leaf"
        if n in seen:
            n = f"{n}_{i}"
        seen.add(n)
        names.append(n)
    return names


def all_steps(directory: str | Path) -> list[int]:
    """The finalized steps in ``directory`` (ascending; empty when there are none)."""
    if not Path(directory).is_dir():
        return []
    return sorted(ocp.utils.checkpoint_steps(Path(directory).absolute()))


def latest_step(directory: str | Path) -> int | None:
    """The newest finalized step in ``directory``, or None when it holds no checkpoint."""
    steps = all_steps(directory)
    return steps[-1] if steps else None


def save(
    directory: str | Path, step: int, state: Any, meta: Mapping[str, Any] | None = None, *, max_to_keep: int | None = 3
) -> None:
    """Write ``state`` (any pytree of arrays, typed keys included) and JSON ``meta`` as ``step``.

    Blocks until the step is on disk. Only the ``max_to_keep`` newest steps are kept (None: all).
    """
    leaves_with_path, _ = jax.tree_util.tree_flatten_with_path(state)
    paths = [jax.tree_util.keystr(p) for p, _ in leaves_with_path]
    names = _names(paths)
    arrays, layout = {}, []
    for name, path, (_, x) in zip(names, paths, leaves_with_path, strict=True):
        key = _is_key(x)
        layout.append(
            dict(
                path=path,
                name=name,
                shape=list(np.shape(x)),
                dtype=str(x.dtype) if hasattr(x, "dtype") else str(np.asarray(x).dtype),
                key_impl=str(jax.random.key_impl(x)) if key else None,
            )
        )
        arrays[name] = jax.random.key_data(x) if key else x
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep, cleanup_tmp_directories=True, enable_async_checkpointing=False
    )
    with ocp.CheckpointManager(Path(directory).absolute(), options=options, item_names=_ITEMS) as m:
        if step in m.all_steps():
            raise CheckpointError(f"{directory} already holds step {step}")
        m.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(arrays),
                meta=ocp.args.JsonSave(dict(meta or {})),
                layout=ocp.args.JsonSave({"leaves": layout}),
            ),
        )
        m.wait_until_finished()


def _sharding(x: Any) -> jax.sharding.Sharding:
    sharding = getattr(x, "sharding", None)
    return sharding if sharding is not None else jax.sharding.SingleDeviceSharding(jax.devices()[0])


def _abstract(layout: list[dict], like: Any) -> tuple[dict, Any]:
    """Orbax restore targets from the template, after checking it against the saved layout."""
    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(like)
    want = {jax.tree_util.keystr(p): x for p, x in leaves_with_path}
    saved = {rec["path"]: rec for rec in layout}
    for path in want:
        if path not in saved:
            raise CheckpointError(f"template leaf {path} is not in the checkpoint (it holds {sorted(saved)})")
    for path in saved:
        if path not in want:
            raise CheckpointError(f"checkpoint leaf {path} is not in the template")
    targets = {}
    for path, x in want.items():
        rec = saved[path]
        dtype = str(x.dtype) if hasattr(x, "dtype") else str(np.asarray(x).dtype)
        if list(np.shape(x)) != rec["shape"] or dtype != rec["dtype"]:
            raise CheckpointError(
                f"leaf {path}: template has {dtype}{list(np.shape(x))}, checkpoint has {rec['dtype']}{rec['shape']}"
            )
        if rec["key_impl"] is not None:
            data = jax.eval_shape(jax.random.key_data, jax.ShapeDtypeStruct(np.shape(x), x.dtype))
            shape, dt = data.shape, data.dtype
        else:
            shape, dt = np.shape(x), np.dtype(dtype)
        targets[rec["name"]] = jax.ShapeDtypeStruct(shape, dt, sharding=_sharding(x))
    return targets, treedef


def restore(directory: str | Path, step: int | None = None, *, like: Any = None) -> tuple[Any, dict]:
    """Read ``step`` (default: the latest) back as ``(state, meta)``.

    ``like`` is a template with the state's structure (arrays or ``jax.ShapeDtypeStruct``s); leaves
    come back as jax arrays with the template's shardings. Without it, the state is a flat dict
    ``{leaf path: array}``. Raises FileNotFoundError when there is no such checkpoint and
    CheckpointError (naming the leaf) when the template does not match.
    """
    steps = all_steps(directory)
    if not steps:
        raise FileNotFoundError(f"no checkpoint in {directory}")
    if step is None:
        step = steps[-1]
    elif step not in steps:
        raise FileNotFoundError(f"no checkpoint step {step} in {directory} (it has steps {steps})")
    path = Path(directory).absolute() / str(step)
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as c:
        head = c.restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore(), layout=ocp.args.JsonRestore()))
        layout = head["layout"]["leaves"]
        targets, treedef = _abstract(layout, like) if like is not None else (None, None)
        arrays = c.restore(path, args=ocp.args.Composite(state=ocp.args.StandardRestore(targets)))["state"]
    leaves = []
    for rec in layout:
        x = arrays[rec["name"]]
        leaves.append(jax.random.wrap_key_data(x, impl=rec["key_impl"]) if rec["key_impl"] is not None else x)
    if like is not None:
        by_path = {rec["path"]: leaf for rec, leaf in zip(layout, leaves, strict=True)}
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(like)[0]]
        state = jax.tree_util.tree_unflatten(treedef, [by_path[p] for p in paths])
    else:
        state = {rec["path"]: leaf for rec, leaf in zip(layout, leaves, strict=True)}
    return state, dict(head["meta"])
