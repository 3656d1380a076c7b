"""Jitted functions kept by the values they close over (diffwmr._memo)."""

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import _memo, book
from diffwmr.scenarios import setup_key


def test_value_keys_are_equal_exactly_for_equal_values():
    key = _memo.value_key
    assert key((1.0, np.arange(3.0), "a")) == key((1.0, np.arange(3.0), "a"))
    assert key(0.0) != key(-0.0)  # equal as numbers, not as program constants
    assert key(1) != key(True) and key(1) != key(1.0)
    assert key(np.zeros(2)) != key(np.zeros(2, np.float32)) != key(np.zeros((2, 1)))
    assert key(jnp.arange(3.0)) == key(np.arange(3.0)) != key(np.arange(3.0) + 1e-16 * 4)
    assert key({"a": 1.0}) != key({"b": 1.0})
    assert key((np.sin,)) == key((np.sin,)) != key((np.cos,))  # functions by identity
    seen = []
    jax.jit(lambda x: seen.append(key((x, 1.0))) or x)(1.0)
    assert seen == [None]  # a traced leaf: nothing to key on


def test_set_ups_built_again_have_one_key_and_gains_are_not_in_it():
    a, b = book.example("3.9"), book.example("3.9")
    assert a is not b and setup_key(a) == setup_key(b)
    assert setup_key(a) == setup_key(a._replace(gains=a.gains._replace(g=60.0)))
    assert setup_key(a) != setup_key(a._replace(steps=a.steps - 1))
    assert setup_key(a) != setup_key(book.example("3.10"))


def test_memoised_keeps_the_most_recent_functions():
    made = []
    make = lambda k: lambda: made.append(k) or k
    for k in range(_memo.SIZE + 1):
        assert _memo.memoised(("test", k), make(k)) == k
    assert _memo.memoised(("test", _memo.SIZE), make("again")) == _memo.SIZE  # kept
    assert _memo.memoised(("test", 0), make("again")) == "again"  # the oldest was dropped
    assert _memo.memoised(("test", None), make("none")) == "none"  # None: never kept
    assert _memo.memoised(("test", None), make("none")) == "none" and made.count("none") == 2
