"""Gains as points of a search space: the bounded-parameter transform (:class:`Free`,
:func:`parametrize`, ``theta`` and ``box`` coordinates) lives in :mod:`diffwmr.bounded` and is
re-exported here; this module adds the pole designs of feedback linearisation."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from diffwmr.bounded import (  # noqa: F401 - re-exported: the tuner's names for them
    SCALES,
    Field,
    Free,
    Parametrization,
    parametrize,
)


class PoleDesign(NamedTuple):
    """Pole placement of the two double integrators of feedback linearisation (book
    3.24–3.34) by natural frequency and damping: ``s² + k2 s + k1 = s² + 2ζ_x ω_x s + ω_x²``
    (x axis), likewise ``k3, k4`` (y axis). The defaults are the book's poles ``−2 ± i``."""

    wn_x: Any = math.sqrt(5.0)
    zeta_x: Any = 2.0 / math.sqrt(5.0)
    wn_y: Any = math.sqrt(5.0)
    zeta_y: Any = 2.0 / math.sqrt(5.0)


class PolePairDesign(NamedTuple):
    """Pole placement by pole locations: the conjugate pairs ``re_x ± i im_x`` and
    ``re_y ± i im_y`` (1/s). The defaults are the book's poles ``−2 ± i``."""

    re_x: Any = -2.0
    im_x: Any = 1.0
    re_y: Any = -2.0
    im_y: Any = 1.0


class TiedPoleDesign(NamedTuple):
    """Both axes of feedback linearisation on one pole pair: ``ω_x = ω_y = wn`` (rad/s),
    ``ζ_x = ζ_y = zeta``, so the law has two free parameters (the regret experiment's
    (ω_n, ζ) grid). The defaults are the book's poles ``−2 ± i``."""

    wn: Any = math.sqrt(5.0)
    zeta: Any = 2.0 / math.sqrt(5.0)


POLE_DESIGNS = ("wn_zeta", "wn_zeta_tied", "locations")


def poles(gains_type, by="wn_zeta", bounds=None, design=None):
    """Tune a feedback-linearisation law (gains ``k1 … k4``) by its poles.

    ``by="wn_zeta"`` (:class:`PoleDesign`): ``k1 = ω_x²``, ``k2 = 2 ζ_x ω_x``, ``k3 = ω_y²``,
    ``k4 = 2 ζ_y ω_y``, ``ω`` and ``ζ`` on log scales (default bounds ``ω ∈ [0.2, 10]`` rad/s,
    ``ζ ∈ [0.2, 3]``); ``by="wn_zeta_tied"`` (:class:`TiedPoleDesign`): the same with one
    ``(wn, zeta)`` for both axes. ``by="locations"`` (:class:`PolePairDesign`): the poles
    ``re ± i im`` through :func:`diffwmr.poles.double_integrator_gains` (default bounds
    ``re ∈ [−10, −0.1]``, ``im ∈ [0, 5]``). Every design is stable.

    Args:
        gains_type: the law's gains NamedTuple class, with fields ``k1 … k4``.
        by: one of :data:`POLE_DESIGNS`.
        bounds: field → ``(lo, hi)`` overriding the default bounds.
        design: the starting design (default: the book's poles ``−2 ± i``).
    """
    missing = {"k1", "k2", "k3", "k4"} - set(getattr(gains_type, "_fields", ()))
    if missing:
        name = getattr(gains_type, "__name__", gains_type)
        raise ValueError(f"pole placement needs gains k1…k4; {name} lacks {sorted(missing)}")
    if by == "wn_zeta":
        template = PoleDesign() if design is None else design
        free = {"wn_x": (0.2, 10.0, "log"), "zeta_x": (0.2, 3.0, "log")}
        free.update({"wn_y": free["wn_x"], "zeta_y": free["zeta_x"]})

        def build(d):
            k1, k2 = d.wn_x**2, 2.0 * d.zeta_x * d.wn_x
            k3, k4 = d.wn_y**2, 2.0 * d.zeta_y * d.wn_y
            return gains_type(k1=k1, k2=k2, k3=k3, k4=k4)

    elif by == "wn_zeta_tied":
        template = TiedPoleDesign() if design is None else design
        free = {"wn": (0.2, 10.0, "log"), "zeta": (0.2, 3.0, "log")}

        def build(d):
            k1, k2 = d.wn**2, 2.0 * d.zeta * d.wn
            return gains_type(k1=k1, k2=k2, k3=k1, k4=k2)

    elif by == "locations":
        from diffwmr.poles import conjugate_pair, double_integrator_gains

        template = PolePairDesign() if design is None else design
        free = {"re_x": (-10.0, -0.1), "im_x": (0.0, 5.0)}
        free.update({"re_y": free["re_x"], "im_y": free["im_x"]})

        def build(d):
            k1, k2 = double_integrator_gains(conjugate_pair(d.re_x, d.im_x))
            k3, k4 = double_integrator_gains(conjugate_pair(d.re_y, d.im_y))
            return gains_type(k1=k1, k2=k2, k3=k3, k4=k4)

    else:
        raise ValueError(f"by must be one of {POLE_DESIGNS}, got {by!r}")
    for name, value in (bounds or {}).items():
        if name not in free:
            raise ValueError(f"pole design field {name!r} is not one of {list(free)}")
        free[name] = value
    return parametrize(template, free, build)
