"""The book's worked examples (chapter 3) as ready set-ups: ``example(num)`` → :class:`Setup`.

Each set-up follows the book's example code to the letter: forward Euler at the book's ``Ts``, one
control step per sample of ``t = 0:Ts:T`` (``floor(T/Ts) + 1`` steps), the book's starts,
goals, gains, saturations and flags.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

from diffwmr.simulate import Setup

__all__ = [
    "EXAMPLES",
    "LAW_EXAMPLES",
    "PROFILE_EXAMPLES",
    "Setup",
    "book_steps",
    "example",
    "profile_example",
]


def book_steps(T, Ts):
    """The book's number of control steps for ``t = 0:Ts:T``: ``floor(T/Ts) + 1``."""
    return math.floor(T / Ts + 1e-9) + 1


EXAMPLES: dict[str, Callable[[], Setup]] = {}
"""The closed-loop examples: number → builder of its :class:`Setup`."""
PROFILE_EXAMPLES: dict[str, Callable] = {}

LAW_EXAMPLES = {
    "reference_position": "3.1",
    "intermediate_point": "3.3",
    "intermediate_direction": "3.4",
    "line_circle": "3.5",
    "line_segments": "3.6",
    "moving_point": "3.7",
    "feedback_linearization": "3.8",
    "linear_tracking": "3.9",
    "nonlinear_tracking": "3.10",
    "periodic_tracking": "3.11",
    "four_state_tracking": "3.12",
    "mpc_tracking": "3.13",
    "pso_tracking": "3.14",
    "visual_servoing": "3.16",
}
"""The first book example whose closed loop runs each law (tested against the examples)."""
"""The planning examples (3.17): number → builder of its
:class:`~diffwmr.velocity_profile.ProfileProblem`."""


def book_example(num, planning=False):
    """Register a builder as the book's example ``num`` (``planning``: a velocity-profile
    problem, not a closed loop)."""

    def wrap(builder):
        (PROFILE_EXAMPLES if planning else EXAMPLES)[num] = builder
        return builder

    return wrap


def _number(num, table):
    if isinstance(num, float) and f"{num}0" in table:
        raise TypeError(
            f"example number {num!r} is ambiguous as a float ({num} or {num}0?): pass a string"
        )
    return str(num)


def example(num) -> Setup:
    """The closed-loop set-up of the book's example ``num`` (e.g. ``"3.9"``); ``EXAMPLES``
    lists them. The planning example 3.17 is :func:`profile_example` (``example("3.17")``
    still returns it, deprecated, for one release)."""
    num = _number(num, EXAMPLES)
    if num in PROFILE_EXAMPLES:
        warnings.warn(
            f"book.example({num!r}) is a velocity-profile problem: use "
            f"book.profile_example({num!r})",
            DeprecationWarning,
            stacklevel=2,
        )
        return PROFILE_EXAMPLES[num]()
    if num not in EXAMPLES:
        raise ValueError(f"example must be one of {sorted(EXAMPLES, key=_order)}, got {num!r}")
    return EXAMPLES[num]()


def profile_example(num):
    """The velocity-profile problem of the book's example ``num`` (``"3.17"``)."""
    num = _number(num, PROFILE_EXAMPLES)
    if num not in PROFILE_EXAMPLES:
        raise ValueError(f"profile example must be one of {sorted(PROFILE_EXAMPLES)}, got {num!r}")
    return PROFILE_EXAMPLES[num]()


def closed_loop_example(num, where="example"):
    """``example(num)``, or ValueError naming the config key ``where`` and the examples
    allowed when ``num`` is a planning example (3.17) or unknown."""
    if str(num) in PROFILE_EXAMPLES:
        raise ValueError(
            f"config key {where}: example {num} has no controller to simulate; one of "
            f"{sorted(EXAMPLES, key=_order)}"
        )
    return example(num)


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


@book_example("3.7")
def _example_3_7():
    """Ackermann car chasing the moving reference point: ``Ts = 0.03``, 30 s, ``d = 0.1``."""
    from diffwmr.controllers import make
    from diffwmr.controllers.tracking import MovingPointGains
    from diffwmr.models import Ackermann
    from diffwmr.references import FigureEight

    return Setup(
        name="3.7",
        title="moving reference point, Ackermann (v = 5D, α = 2 arctan(tan e))",
        model=Ackermann(d=0.1, alpha_max=math.pi / 4),
        controller=make("moving_point", drive="ackermann", v_max=0.8),
        gains=MovingPointGains(K_v=5.0, K_phi=2.0),
        q0=(1.1, 0.8, 0.0),
        reference=FigureEight(),
        dt=0.03,
        steps=book_steps(30.0, 0.03),
        options={},
    )


@book_example("3.8")
def _example_3_8():
    """Feedback linearisation, poles ``−2 ± i`` on both axes, start ``(x_r(0) + 0.05,
    y_r(0) − 0.1, 0)``; as the book's code, the velocity states start at ``(ẋ_r(0), ẏ_r(0))``
    and the ``v`` integrator at ``v_ref(0)`` (the controller's default ``start``)."""
    from diffwmr.controllers import make
    from diffwmr.controllers.tracking import feedback_linearization_gains
    from diffwmr.poles import conjugate_pair
    from diffwmr.references import FigureEight

    x0, y0 = FigureEight().position(0.0)  # (the position alone: no eager derivatives)
    return _tracking_setup(
        "3.8",
        "feedback linearisation (poles −2 ± i)",
        make("feedback_linearization", dt=0.033),
        feedback_linearization_gains(conjugate_pair(-2.0, 1.0)),
        (float(x0) + 0.05, float(y0) - 0.1, 0.0),
    )


@book_example("3.10")
def _example_3_10():
    """Nonlinear tracking law, ``ζ = 0.9``, ``g = 85``, start ``(1.1, 0.8, 0)``."""
    from diffwmr.controllers import make
    from diffwmr.controllers.tracking import TrackingGains

    return _tracking_setup(
        "3.10",
        "nonlinear tracking law (ζ = 0.9, g = 85)",
        make("nonlinear_tracking"),
        TrackingGains(zeta=0.9, g=85.0),
        (1.1, 0.8, 0.0),
    )


@book_example("3.11")
def _example_3_11():
    """Periodic tracking law, ``ζ = 0.9``, ``g = 85``, start ``(1.1, 0.8, 0)``."""
    from diffwmr.controllers import make
    from diffwmr.controllers.tracking import TrackingGains

    return _tracking_setup(
        "3.11",
        "periodic tracking law (ζ = 0.9, g = 85)",
        make("periodic_tracking"),
        TrackingGains(zeta=0.9, g=85.0),
        (1.1, 0.8, 0.0),
    )


@book_example("3.12")
def _example_3_12():
    """Four-state tracking law, ``ζ = 0.9``, ``g = 85``, ``a = 10``, ``n = 2``."""
    from diffwmr.controllers import make
    from diffwmr.controllers.tracking import FourStateGains

    return _tracking_setup(
        "3.12",
        "four-state tracking law (ζ = 0.9, g = 85, a = 10, n = 2)",
        make("four_state_tracking"),
        FourStateGains(zeta=0.9, g=85.0, a=10.0, n=2.0),
        (1.1, 0.8, 0.0),
    )


# --- 3.2 Control to a reference pose and along a path (Examples 3.1, 3.3–3.6) ---------------

_START_3_3 = (1.0, 0.0, 100.0 * math.pi / 180.0)  # (1, 0, 100°) of Examples 3.3–3.5


def _pose_setup(name, title, controller, gains, q0, reference, T, model=None, **options):
    """A set-up of section 3.2: forward Euler at ``Ts = 0.03`` for ``T`` seconds."""
    from diffwmr.models import DiffDrive

    return Setup(
        name=name,
        title=title,
        model=DiffDrive() if model is None else model,
        controller=controller,
        gains=gains,
        q0=q0,
        reference=reference,
        dt=0.03,
        steps=book_steps(T, 0.03),
        options=options,
    )


@book_example("3.1")
def _example_3_1():
    """Ackermann car to the point (4, 4) from (1, 0, −π): ``v = 0.3 D`` (``|v| ≤ 0.8``),
    ``α = 0.2 (φ_r − φ)`` (``|α| ≤ π/4``), error and heading not wrapped, ``d = 0.1``, 30 s.
    """
    from diffwmr.controllers.pose import ReferencePositionGains, reference_position
    from diffwmr.models import Ackermann
    from diffwmr.references import Pose

    return _pose_setup(
        "3.1",
        "Ackermann drive to a reference point",
        reference_position(drive="ackermann", wrap_error=False, v_max=0.8),
        ReferencePositionGains(K1=0.2, K2=0.3, D_stop=0.0),
        (1.0, 0.0, -math.pi),
        Pose(4.0, 4.0, 0.0),
        30.0,
        model=Ackermann(d=0.1, alpha_max=math.pi / 4),
        wrap_heading=False,
    )


@book_example("3.3")
def _example_3_3():
    """Via an intermediate point: ``r = 0.5``, ``d_tol = 0.05``, ``v = 0.8 D``, ``ω = 5 e_φ``."""
    from diffwmr.controllers.pose import IntermediatePointGains, intermediate_point
    from diffwmr.references import Pose

    return _pose_setup(
        "3.3",
        "reference pose via an intermediate point",
        intermediate_point(),
        IntermediatePointGains(Kv=0.8, Kw=5.0, r=0.5, d_tol=0.05),
        _START_3_3,
        Pose(4.0, 4.0, 0.0),
        15.0,
    )


@book_example("3.4")
def _example_3_4():
    """Via an intermediate direction: ``r = 0.2``, ``v = 0.8 D``, ``ω = 5 e_φ``, no stop rule."""
    from diffwmr.controllers.pose import IntermediateDirectionGains, intermediate_direction
    from diffwmr.references import Pose

    return _pose_setup(
        "3.4",
        "reference pose via an intermediate direction",
        intermediate_direction(),
        IntermediateDirectionGains(Kv=0.8, Kw=5.0, r=0.2),
        _START_3_3,
        Pose(4.0, 4.0, 0.0),
        15.0,
    )


@book_example("3.5")
def _example_3_5():
    """Along a line and a circle: ``a_max = 5``, ``v_max = 0.4``, accuracy ``v_max Ts``,
    curve zone 0.6, ``R = 0.297`` (the book gives no heading gain: ``K = 20``, see
    :func:`diffwmr.controllers.pose.line_circle`).
    """
    from diffwmr.controllers.pose import LineCircleGains, line_circle
    from diffwmr.references import Pose

    return _pose_setup(
        "3.5",
        "reference pose along a line and a circular arc",
        line_circle(dt=0.03),
        LineCircleGains(K=20.0, R=0.297, curve_zone=0.6, v_max=0.4, a_max=5.0),
        _START_3_3,
        Pose(4.0, 4.0, 0.0),
        15.0,
    )


@book_example("3.6")
def _example_3_6():
    """Line segments through (3,0) (6,4) (3,4) (3,1) (0,3) from (5, 1, 0.6π):
    ``K1 = 5``, ``K2 = 3``, ``V0 = 0.4``, 30 s.
    """
    from diffwmr.controllers.path import LineSegmentsGains, line_segments
    from diffwmr.references import Waypoints

    points = ((3.0, 0.0), (6.0, 4.0), (3.0, 4.0), (3.0, 1.0), (0.0, 3.0))
    return _pose_setup(
        "3.6",
        "following line segments",
        line_segments(),
        LineSegmentsGains(K1=5.0, K2=3.0, V0=0.4),
        (5.0, 1.0, 0.6 * math.pi),
        Waypoints(points),
        30.0,
    )


# --- 3.3 Predictive, PSO-based and visual control; 3.4 velocity profile (Examples 3.13–3.17)


@book_example("3.13")
def _example_3_13():
    """Model predictive tracking: ``h = 4``, ``Q = diag(1, 40, 0.1)``, ``R = diag(1e-3, 1e-3)``,
    ``a_r = 0.65``, ``|v| ≤ 1``, ``|ω| ≤ 15``, start ``(1.1, 0.8, 0)``."""
    from diffwmr.controllers import make
    from diffwmr.controllers.mpc import MPCGains

    return _tracking_setup(
        "3.13",
        "model predictive tracking (h = 4, a_r = 0.65)",
        make("mpc_tracking", dt=0.033, horizon=4, v_max=1.0, omega_max=15.0),
        MPCGains(Q=(1.0, 40.0, 0.1), R=(1e-3, 1e-3), a_r=0.65),
        (1.1, 0.8, 0.0),
    )


def _pso_setup(num, horizon):
    from diffwmr.controllers import make
    from diffwmr.controllers.pso_control import PSOGains

    return _tracking_setup(
        num,
        f"PSO tracking ({'one-step' if horizon == 1 else f'H = {horizon}'} prediction, seed 0)",
        make("pso_tracking", dt=0.033, horizon=horizon, seed=0),
        PSOGains(Q=(4.0, 80.0, 0.1), R=(1e-4, 1e-4)),
        (1.1, 0.8, 0.0),
    )


@book_example("3.14")
def _example_3_14():
    """PSO tracking, one-step prediction: 25 particles, 20 iterations, ``Q = diag(4, 80, 0.1)``,
    ``R = 1e-4 I``, ``|v| ≤ 1``, ``|ω| ≤ 15``; stochastic (seed 0)."""
    return _pso_setup("3.14", 1)


@book_example("3.15")
def _example_3_15():
    """PSO tracking as 3.14 with an ``H = 3`` step, input-held prediction (seed 0)."""
    return _pso_setup("3.15", 3)


@book_example("3.16")
def _example_3_16():
    """Visual servoing to the floor point ``(4, 4)``: ``Ts = 0.03``, 15 s, start
    ``(1, 0, 100°)``, ``αf = 300``, 1024×768 image, camera 0.5 m high tilted 45° down."""
    from diffwmr.controllers import make
    from diffwmr.controllers.visual import Camera, VisualGains
    from diffwmr.models import DiffDrive
    from diffwmr.references import Pose

    return Setup(
        name="3.16",
        title="image-based visual servoing to the point (4, 4)",
        model=DiffDrive(),
        controller=make("visual_servoing", tolerance=1.0),
        gains=VisualGains(k_v=0.002, k_omega=0.005, camera=Camera()),
        q0=(1.0, 0.0, math.radians(100.0)),
        reference=Pose(4.0, 4.0, 0.0),
        dt=0.03,
        steps=book_steps(15.0, 0.03),
        options={},
    )


def _figure_eight_path(u):
    import jax.numpy as jnp

    return jnp.cos(u), jnp.sin(2.0 * u)


@book_example("3.17", planning=True)
def _example_3_17():
    """Optimal velocity profile on ``x = cos u``, ``y = sin 2u``, ``u ∈ [0, 2π]``:
    ``a_r,max = 4``, ``a_t,max = 2``, no speed limits, step 0.001. ``run()`` returns the
    :class:`~diffwmr.velocity_profile.VelocityProfile` (``total_time``), not a Rollout."""
    from diffwmr.velocity_profile import ProfileProblem

    return ProfileProblem(
        name="3.17",
        title="optimal velocity profile (a_r,max = 4, a_t,max = 2)",
        path=_figure_eight_path,
        u_start=0.0,
        u_end=2.0 * math.pi,
        a_r_max=4.0,
        a_t_max=2.0,
        step=1e-3,
    )
