"""The book's worked examples as ready set-ups (DESIGN.md contract: ``example(num)``).

Each set-up follows EQUATIONS.md to the letter: forward Euler at the book's ``Ts``, one
control step per sample of ``t = 0:Ts:T`` (``floor(T/Ts) + 1`` steps), the book's starts,
goals, gains, saturations and flags.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

from diffwmr.simulate import simulate


class Setup(NamedTuple):
    """Everything one rollout needs; ``run()`` simulates it.

    ``options`` holds the further keyword arguments of :func:`diffwmr.simulate`
    (``integrator``, ``actuator``, ``controller_model``, ``wrap_heading`` …).
    """

    name: str
    title: str
    model: Any
    controller: Any
    gains: Any
    q0: Any
    reference: Any
    dt: float
    steps: int
    options: dict

    def run(self, gains=None, q0=None, **overrides):
        """Simulate the set-up (optionally with other gains, start or simulate options)."""
        options = {**self.options, **overrides}
        return simulate(
            options.pop("model", self.model),
            self.controller,
            self.gains if gains is None else gains,
            self.q0 if q0 is None else q0,
            options.pop("reference", self.reference),
            dt=self.dt,
            steps=self.steps,
            **options,
        )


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
