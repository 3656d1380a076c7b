"""Jitted functions memoised by the values they close over.

A study's chunk, a scenario draw and a replay close over their set-up (model, controller,
reference, options) and the scenario spec's structure, so each call of :func:`jax.jit` on a
fresh closure traced and lowered its program again, even for a set-up equal to the last one
(a sweep over spreads, a config prepared twice, the tuner's validation study and the study
that follows it): about 1 s a program for a tracking law on a CPU core. JAX's own caches
key a function by its identity; here the function is kept under a key of the values it
closes over (:func:`value_key`), so equal set-ups share one traced and compiled program.
"""

from __future__ import annotations

import collections

import jax
import numpy as np

from diffwmr.validation import is_concrete

SIZE = 32
"""Functions kept (the most recently used); each holds its compiled programs."""

_FUNCTIONS: collections.OrderedDict = collections.OrderedDict()


def value_key(tree):
    """A hashable key of ``tree``'s structure and of every leaf's value (arrays by dtype,
    shape and bytes; floats by their bits, so ``-0.0`` is not ``0.0``; functions by
    identity), or ``None`` where a leaf is a tracer or unhashable: equal keys close over
    equal values."""
    if not is_concrete(tree):
        return None
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    keys = []
    for leaf in leaves:
        if isinstance(leaf, (np.ndarray, np.generic, jax.Array)):
            a = np.asarray(leaf)
            keys.append(("array", a.dtype.str, a.shape, a.tobytes()))
        elif isinstance(leaf, float):
            keys.append(("float", leaf.hex()))
        else:
            keys.append((type(leaf), leaf))
    key = (treedef, tuple(keys))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def memoised(key, make):
    """``make()`` kept under ``key`` (a hashable tuple whose first item names the kind of
    function) for the :data:`SIZE` most recently used keys; a key with a ``None`` in it
    (see :func:`value_key`) keeps nothing."""
    if any(part is None for part in key):
        return make()
    if key in _FUNCTIONS:
        _FUNCTIONS.move_to_end(key)
        return _FUNCTIONS[key]
    _FUNCTIONS[key] = function = make()
    while len(_FUNCTIONS) > SIZE:
        _FUNCTIONS.popitem(last=False)
    return function
