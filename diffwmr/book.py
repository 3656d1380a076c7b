"""The book's worked examples as ready set-ups (DESIGN.md contract: ``example(num)``).

Each set-up follows EQUATIONS.md to the letter: forward Euler at the book's ``Ts``, one
control step per sample of ``t = 0:Ts:T`` (``floor(T/Ts) + 1`` steps), the book's starts,
goals, gains, saturations and flags.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from diffwmr.simulate import Setup

__all__ = ["EXAMPLES", "Setup", "book_steps", "example"]


def book_steps(T, Ts):
    """The book's number of control steps for ``t = 0:Ts:T``: ``floor(T/Ts) + 1``."""
    return math.floor(T / Ts + 1e-9) + 1


EXAMPLES: dict[str, Callable[[], Setup]] = {}


def book_example(num):
    """Register a set-up builder as the book's example ``num``."""

    def wrap(builder):
        EXAMPLES[num] = builder
        return builder

    return wrap


def example(num) -> Setup:
    """The set-up of the book's example ``num`` (e.g. ``"3.9"``); ``EXAMPLES`` lists them."""
    num = str(num)
    if num not in EXAMPLES:
        raise ValueError(f"example must be one of {sorted(EXAMPLES, key=_order)}, got {num!r}")
    return EXAMPLES[num]()


def _order(num):
    return tuple(int(p) for p in num.split("."))


# Worked examples are registered below, one section of the book after another.
