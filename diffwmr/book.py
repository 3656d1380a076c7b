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


# --- 3.3 Trajectory tracking (Examples 3.7–3.12) ------------------------------------------


def _tracking_setup(name, title, controller, gains, q0, **options):
    """A figure-eight tracking set-up at the book's ``Ts = 0.033`` for 30 s (910 steps)."""
    from diffwmr.models import DiffDrive
    from diffwmr.references import FigureEight

    return Setup(
        name=name,
        title=title,
        model=options.pop("model", DiffDrive()),
        controller=controller,
        gains=gains,
        q0=q0,
        reference=FigureEight(),
        dt=0.033,
        steps=book_steps(30.0, 0.033),
        options=options,
    )


@book_example("3.9")
def _example_3_9():
    """Linear tracking law, scheduled gains ``ζ = 0.9``, ``g = 85``, start ``(1.1, 0.8, 0)``."""
    from diffwmr.controllers import make
    from diffwmr.controllers.tracking import TrackingGains

    return _tracking_setup(
        "3.9",
        "linear tracking law (ζ = 0.9, g = 85)",
        make("linear_tracking"),
        TrackingGains(zeta=0.9, g=85.0),
        (1.1, 0.8, 0.0),
    )
