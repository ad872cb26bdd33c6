"""Checkpoints (orbax) and the policy bundle every later stage reads.

A run directory:
    config.json          the resolved stage config (written once, atomically)
    checkpoints/<step>/  orbax checkpoints: `state` (the whole training state as a dict of arrays)
                         and `meta` (JSON: step counters, wall time). Orbax writes a checkpoint
                         under a temporary name and renames it when complete, so an interrupted
                         save never leaves a step directory that `latest_step` would pick.
    policy.msgpack       the final actor + observation normaliser (flax serialization)

Everything saved is a plain nested dict of arrays so that it restores without the training code's
classes (the exporter needs only the actor and normaliser).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np
import orbax.checkpoint as ocp

from .errors import GuidedogInputError


def manager(run_dir: str | Path, max_to_keep: int = 3) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                        enable_async_checkpointing=False)
    return ocp.CheckpointManager(Path(run_dir).resolve() / "checkpoints", options=opts,
                                 item_names=("state", "meta"))


def save(mgr: ocp.CheckpointManager, step: int, state: Any, meta: dict) -> None:
    state = jax.tree_util.tree_map(np.asarray, state)
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           meta=ocp.args.JsonSave(meta)))
    mgr.wait_until_finished()


def restore(mgr: ocp.CheckpointManager, step: int | None = None, target: Any = None) -> tuple[Any, dict]:
    """(state, meta) of `step` (default: the latest complete one). With `target` (a pytree of
    arrays of the right shapes) the state comes back in that structure."""
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise GuidedogInputError(mgr.directory, "no complete checkpoint in this directory")
    restore_state = (ocp.args.StandardRestore(jax.tree_util.tree_map(np.asarray, target))
                     if target is not None else ocp.args.StandardRestore())
    try:
        out = mgr.restore(step, args=ocp.args.Composite(state=restore_state, meta=ocp.args.JsonRestore()))
    except ValueError as e:
        if "tree structures do not match" not in str(e):
            raise
        # e.g. a run written before a field was added to the training state (the env's extras)
        raise GuidedogInputError(Path(mgr.directory) / str(step), "this checkpoint holds a different training "
                                 "state than this version of mjx_guidedog builds (written by another version?): "
                                 "resume it with that version, or start a new --workdir") from None
    return out["state"], out["meta"]


# ------------------------------------------------------------------------- the policy bundle
def save_policy(path: str | Path, actor_params, normalizer: dict, meta: dict) -> None:
    """Final parameters: {'actor': params, 'normalizer': {mean, var, count}, 'meta': JSON text}."""
    path = Path(path)
    blob = flax.serialization.msgpack_serialize({
        "actor": jax.tree_util.tree_map(np.asarray, actor_params),
        "normalizer": jax.tree_util.tree_map(np.asarray, normalizer),
        "meta": json.dumps(meta, sort_keys=True),
    })
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    tmp.replace(path)


def load_policy(path: str | Path) -> tuple[dict, dict, dict]:
    """(actor params, normalizer dict, meta) from a policy.msgpack, a run directory or an orbax
    step directory (checkpoints/<step>). Errors name the path and the problem."""
    path = Path(path)
    if path.is_dir() and (path / "policy.msgpack").is_file() and not (path / "checkpoints").is_dir():
        path = path / "policy.msgpack"
    if path.is_file():
        try:
            d = flax.serialization.msgpack_restore(path.read_bytes())
            return d["actor"], d["normalizer"], json.loads(d["meta"])
        except Exception as e:  # msgpack / key errors: a corrupt or foreign file
            raise GuidedogInputError(path, f"not a policy file ({type(e).__name__}: {e})") from None
    if not path.exists():
        raise GuidedogInputError(path, "checkpoint not found")
    if (path / "checkpoints").is_dir():  # a run directory: its latest checkpoint
        mgr = manager(path)
        state, meta = restore(mgr)
        run_dir = path
    elif (path / "state").is_dir():  # checkpoints/<step>
        mgr = manager(path.parent.parent)
        try:
            step = int(path.name)
        except ValueError:
            raise GuidedogInputError(path, "a checkpoint step directory must be named by its step") from None
        state, meta = restore(mgr, step)
        run_dir = path.parent.parent
    else:
        raise GuidedogInputError(path, "neither a policy.msgpack, a run directory nor a checkpoint step")
    if "actor" not in state or "normalizer" not in state:
        raise GuidedogInputError(path, "checkpoint holds no actor/normalizer")
    cfg_path = Path(run_dir) / "config.json"
    meta = dict(meta)
    if cfg_path.is_file():
        meta["config"] = json.loads(cfg_path.read_text())
    return state["actor"], state["normalizer"], meta


# ------------------------------------------------------------------ any pytree (the agent state)
def save_tree(path: str | Path, tree, meta: dict) -> None:
    """A pytree's leaves (by position) + JSON meta; restore with `load_tree(path, template)`. Used
    for the final REDQ agent (actor, critics, targets, optimiser states) that fine-tuning starts
    from."""
    path = Path(path)
    leaves = {str(i): np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(tree))}
    blob = flax.serialization.msgpack_serialize({"leaves": leaves, "meta": json.dumps(meta, sort_keys=True)})
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(blob)
    tmp.replace(path)


def load_tree(path: str | Path, template):
    """(tree in the template's structure, meta); shapes must match the template."""
    path = Path(path)
    try:
        d = flax.serialization.msgpack_restore(path.read_bytes())
        saved, meta = d["leaves"], json.loads(d["meta"])
    except FileNotFoundError:
        raise GuidedogInputError(path, "file not found") from None
    except Exception as e:
        raise GuidedogInputError(path, f"not a saved tree ({type(e).__name__}: {e})") from None
    leaves, treedef = jax.tree_util.tree_flatten(template)
    if len(saved) != len(leaves):
        raise GuidedogInputError(path, f"holds {len(saved)} arrays, the expected structure {len(leaves)}")
    out = []
    for i, ref in enumerate(leaves):
        x = np.asarray(saved[str(i)])
        if x.shape != np.shape(ref):
            raise GuidedogInputError(path, f"array {i} has shape {x.shape}, expected {np.shape(ref)}")
        out.append(jax.numpy.asarray(x, dtype=ref.dtype))
    return jax.tree_util.tree_unflatten(treedef, out), meta
