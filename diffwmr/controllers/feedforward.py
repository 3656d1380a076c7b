"""Open-loop feedforward from flatness (book 3.16–3.23)."""

from __future__ import annotations

from typing import NamedTuple

from diffwmr.controllers.base import Controller, register, stateless_init
from diffwmr.layout import command_like


class FeedforwardGains(NamedTuple):
    """The open-loop law has no gains."""


@register("feedforward")
def feedforward():
    """``u = (v_ref(t), ω_ref(t))`` applied open loop (book 3.22–3.23).

    On an Ackermann plant :func:`diffwmr.simulate` turns it into ``α_ref = arctan(d ω_ref / v_ref)``
    by structural equivalence. With an exact model it reproduces the reference exactly.
    """

    def step(gains, state, q, reference, t):
        del gains
        ref = reference.sample(t)
        return command_like(q, ref.v, ref.omega), state

    return Controller(stateless_init, step, FeedforwardGains(), pose="soa")


class ConstantGains(NamedTuple):
    """The constant command ``(v, omega)`` (m/s, rad/s)."""

    v: float = 0.2
    omega: float = 0.5


@register("constant")
def constant():
    """A constant open-loop command ``u = (v, ω)``: the robot drives a circle of radius ``v/ω``."""

    def step(gains, state, q, reference, t):
        del reference, t
        return command_like(q, gains.v, gains.omega), state

    return Controller(stateless_init, step, ConstantGains(), pose="soa")
