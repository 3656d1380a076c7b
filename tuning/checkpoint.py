"""Checkpoints of a tuning run: one ``.npz`` holding the metadata (JSON) and the leaves of the
state's pytrees, written atomically (:func:`diffwmr.files.write_npz`).

A checkpoint is read defensively (:func:`diffwmr.files.read_npz`): a file that is not a small
zip of the expected entries is refused as corrupt before anything is decompressed; metadata
of another format or config, or of unknown phases or history, is refused before anything is
written; every restored leaf must have the template's shape and dtype and be finite.
"""

from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.files import Corrupt, read_npz, write_npz

FORMAT = 3  # the checkpoint format version (3: goal scores and validated candidates)
PHASES = ("pso", "gradient", "done")
RESULTS = (None, "box", "theta")
MAX_BYTES = 256 * 2**20  # the largest uncompressed checkpoint read
_ENTRY = re.compile(r"(pso|gradient|result)/[0-9]{1,4}")


def save(path, meta, trees):
    """Write ``meta`` (JSON) and the pytrees' leaves (``{label: tree}``) to ``path``."""
    arrays = {
        f"{label}/{i}": np.asarray(leaf)
        for label, tree in trees.items()
        for i, leaf in enumerate(jax.tree_util.tree_leaves(tree))
    }
    write_npz(path, meta, **arrays)


def _corrupt(path, why):
    return ValueError(f"checkpoint {path} is corrupt ({why}); delete it or run without --resume")


def load(path, digest):
    """``(meta, arrays)`` of the checkpoint at ``path`` written for config hash ``digest``.

    Raises:
        ValueError: corrupt or unreadable (naming why), of another format or config, or with
            metadata this version cannot continue from.
    """
    try:
        meta, arrays = read_npz(path, _ENTRY, limit=MAX_BYTES)
    except Corrupt as err:
        raise _corrupt(path, err.why) from None
    if not isinstance(meta, dict):
        raise _corrupt(path, "its metadata is not a JSON object")
    if meta.get("format") != FORMAT:
        raise ValueError(
            f"checkpoint {path} has format {meta.get('format')!r}, this version writes "
            f"{FORMAT}; run without --resume"
        )
    if meta.get("config_hash") != digest:
        raise ValueError(
            f"checkpoint {path} was written for another config (hash {meta.get('config_hash')}, "
            f"this config {digest}); resume with the same config and precision, or use a new --out"
        )
    _check_meta(path, meta)
    return meta, arrays


def _check_meta(path, meta):
    if meta.get("phase") not in PHASES or meta.get("result") not in RESULTS:
        raise _corrupt(
            path, f"unknown phase {meta.get('phase')!r} or result {meta.get('result')!r}"
        )
    history = meta.get("history")
    if not isinstance(history, list):
        raise _corrupt(path, "its history is not a list")
    for i, record in enumerate(history):
        ok = (
            isinstance(record, dict)
            and record.get("phase") in PHASES[:2]
            and record.get("iteration") == i + 1
            and _finite(record.get("loss"))
            and _validated(record.get("validation"), record.get("candidate"))
        )
        if not ok:
            raise _corrupt(path, f"history record {i} is malformed")


def _validated(validation, candidate):
    """A record's validation and candidate: both absent, or a finite score and a list of
    finite numbers."""
    if validation is None:
        return candidate is None
    return (
        isinstance(validation, dict)
        and _finite(validation.get("score"))
        and isinstance(candidate, list)
        and all(_finite(x) for x in candidate)
    )


def _finite(x):
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def restore(path, arrays, label, template):
    """The pytree ``label`` of a checkpoint, shaped as ``template``; ValueError unless every
    leaf is there with the template's shape and dtype, and finite."""
    leaves, treedef = jax.tree_util.tree_flatten(template)
    restored = []
    for i, leaf in enumerate(leaves):
        key = f"{label}/{i}"
        leaf = np.asarray(leaf)
        stored = arrays.get(key)
        if stored is None or stored.shape != leaf.shape or stored.dtype != leaf.dtype:
            raise ValueError(
                f"checkpoint {path} does not match this run ({label} state leaf {i}); "
                "resume with the same config, or use a new --out"
            )
        if np.issubdtype(stored.dtype, np.floating):
            # +inf marks a loss not measured yet, as in a fresh state; nothing else may be
            unmeasured = np.isposinf(stored) & np.isposinf(leaf)
            if not np.all(np.isfinite(stored) | unmeasured):
                raise _corrupt(path, f"{label} state leaf {i} holds NaN or infinite values")
        restored.append(jnp.asarray(stored))
    if f"{label}/{len(leaves)}" in arrays:
        raise ValueError(
            f"checkpoint {path} does not match this run ({label} state has more leaves)"
        )
    return jax.tree_util.tree_unflatten(treedef, restored)
