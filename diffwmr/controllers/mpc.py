"""Model predictive trajectory tracking (book 3.3, Example 3.13; Klančar and Škrjanc).

The robot-frame tracking error (:func:`~diffwmr.controllers.base.robot_frame_error`) with the
command split into feedforward and feedback, ``u = (v_ref cos e_φ, ω_ref) + u_fb``, is
linearised along the reference and discretised at ``Ts``:

    ``e(k+1) = A(k) e(k) + B u_fb(k)``,
    ``A(k) = [[1, Ts ω_ref(k), 0], [−Ts ω_ref(k), 1, Ts v_ref(k)], [0, 0, 1]]``,
    ``B = −Ts [[1, 0], [0, 0], [0, 1]]``,

with ``v_ref(k), ω_ref(k)`` sampled at the predicted times ``t + k Ts``. Stacking ``h`` steps
gives the prediction ``Ê = F e(k) + H U`` (``U`` the ``h`` future feedback moves). The error is
asked to follow the reference decay ``e_r(k+i) = a_rⁱ e(k)`` and

    ``J = Σ_{i=1..h} (e_r − ê)ᵀ Q (e_r − ê)(k+i) + Σ_{i=0..h−1} u_fb(k+i)ᵀ R u_fb(k+i)``

is minimised. Unconstrained, ``U = (HᵀQ̄H + R̄)⁻¹ HᵀQ̄ (F_r − F) e(k)``: one ``2h × 2h`` linear
solve per step. Only the first move is applied, ``u = (v_ref cos e_φ, ω_ref) + u_fb(k)``, then
saturated to ``|v| ≤ v_max``, ``|ω| ≤ ω_max``.

The constrained variant keeps the limits inside the optimisation: the total commands of all
``h`` moves, ``u_ff(k+i) + u_fb(k+i)`` with ``u_ff(k+i) = (v_ref(k+i) cos e_φ(k), ω_ref(k+i))``,
must lie in the box, a box-constrained QP solved by a fixed number of diagonally scaled
projected-gradient iterations warm-started at the clipped unconstrained optimum (so with loose
limits it returns the unconstrained optimum exactly).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from diffwmr._math import cos
from diffwmr.controllers.base import (
    Controller,
    check_option_flag,
    check_option_int,
    check_option_positive,
    register,
    robot_frame_error,
    stateless_init,
)
from diffwmr.layout import command_like
from diffwmr.validation import check_range, check_vector


class MPCGains(NamedTuple):
    """Weights of the predictive law (Example 3.13).

    Attributes:
        Q: (3,) diagonal of the error weight on ``(e_x, e_y, e_φ)`` per predicted step.
        R: (2,) diagonal of the weight on ``u_fb = (v_fb, ω_fb)`` per step, > 0.
        a_r: reference error decay per step ``A_r = a_r I`` (-), in ``[0, 1)``.
    """

    Q: Any = (1.0, 40.0, 0.1)
    R: Any = (1e-3, 1e-3)
    a_r: Any = 0.65


def _check_mpc(gains):
    check_vector("gain Q", gains.Q, 3)
    check_vector("gain R", gains.R, 2, positive=True)
    check_range("gain a_r", gains.a_r, 0.0, 1.0, open_high=True)


class Prediction(NamedTuple):
    """The stacked ``h``-step prediction ``Ê = F e + H U`` (book 3.3, MPC).

    Attributes:
        F: (3h, 3) free response. H: (3h, 2h) forced response (lower block triangular).
    """

    F: Any
    H: Any


def error_model(v_ref, omega_ref, dt):
    """``A(k)`` (h, 3, 3) of the discrete error model at (h,) reference speeds; ``B`` (3, 2)."""
    one, zero = jnp.ones_like(v_ref), jnp.zeros_like(v_ref)
    A = jnp.stack(
        [
            jnp.stack([one, dt * omega_ref, zero], -1),
            jnp.stack([-dt * omega_ref, one, dt * v_ref], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        -2,
    )
    B = -dt * jnp.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]], dtype=A.dtype)
    return A, B


def predict(A, B):
    """Stack the time-varying model over the horizon.

    Args:
        A: (h, 3, 3) ``A(k), …, A(k+h−1)``; B: (3, 2).
    Returns:
        :class:`Prediction`:
        ``ê(k+i) = A(k+i−1)…A(k) e(k) + Σ_{j<i} A(k+i−1)…A(k+j+1) B u(k+j)``.
    """
    h = A.shape[0]
    eye = jnp.eye(3, dtype=A.dtype)
    zero = jnp.zeros((3, 2), A.dtype)
    F_rows, H_rows = [], []
    for i in range(1, h + 1):
        # M[j] = A(k+i−1) … A(k+j+1): the transition from step j+1 to step i
        M = [eye] * i
        for j in range(i - 2, -1, -1):
            M[j] = M[j + 1] @ A[j + 1]
        F_rows.append(M[0] @ A[0])
        H_rows.append(jnp.concatenate([M[j] @ B for j in range(i)] + [zero] * (h - i), axis=1))
    return Prediction(jnp.concatenate(F_rows, 0), jnp.concatenate(H_rows, 0))


def quadratic_program(gains, prediction, e):
    """The QP ``min ½ Uᵀ P U − cᵀ U`` of the horizon: ``P = HᵀQ̄H + R̄``, ``c = HᵀQ̄(F_r − F)e``.

    Args:
        gains: :class:`MPCGains`; prediction: :class:`Prediction` of horizon ``h``; e: (3,).
    Returns:
        ``(P, c)``: (2h, 2h) and (2h,).
    """
    F, H = prediction
    h = H.shape[1] // 2
    Q = jnp.tile(jnp.asarray(gains.Q, H.dtype), h)
    R = jnp.tile(jnp.asarray(gains.R, H.dtype), h)
    decay = jnp.repeat(jnp.asarray(gains.a_r, H.dtype) ** jnp.arange(1, h + 1), 3)
    target = decay * jnp.tile(e, h) - F @ e  # e_r − free response
    HtQ = H.T * Q
    return HtQ @ H + jnp.diag(R), HtQ @ target


def box_qp(P, c, lo, hi, x0, iterations):
    """Minimise ``½ xᵀPx − cᵀx`` on ``lo ≤ x ≤ hi`` by projected gradient (P symmetric > 0).

    The step is scaled by ``diag(P)⁻¹`` (projection onto a box is still the clip in that metric)
    and by the Gershgorin bound of ``λ_max(D^{-½} P D^{-½})``, so every step decreases the cost.
    """
    d = jnp.diag(P)
    scaled = jnp.abs(P) / jnp.sqrt(d[:, None] * d[None, :])
    step = 1.0 / (d * jnp.max(jnp.sum(scaled, axis=1)))

    def body(_, x):
        return jnp.clip(x - step * (P @ x - c), lo, hi)

    return jax.lax.fori_loop(0, iterations, body, jnp.clip(x0, lo, hi))


LIMITS = {"horizon": 100, "iterations": 10**4}
"""The largest horizon (steps; its QP is ``2h × 2h`` a scenario) and QP iterations."""


@register(
    "mpc_tracking",
    tunable=("Q", "R"),
    bounds={"Q": (1e-2, 1e3), "R": (1e-5, 1e-1)},
    book_example="3.13",
)
def mpc_tracking(dt, horizon=4, v_max=1.0, omega_max=15.0, constrained=False, iterations=100):
    """Predictive trajectory tracking (book Example 3.13), see the module docstring.

    Args:
        dt: sampling time ``Ts`` of the discrete error model (s).
        horizon: prediction horizon ``h`` (steps), an integer in ``[1, 100]``.
        v_max: speed limit (m/s); omega_max: yaw-rate limit (rad/s).
        constrained: keep the limits inside the optimisation (box-constrained QP) instead of
            only saturating the applied move.
        iterations: projected-gradient iterations of the constrained QP (at most 10⁴).
    Returns:
        A :class:`~diffwmr.controllers.Controller` with :class:`MPCGains` (book values); the
        command is ``(v, ω)``.
    """
    check_option_positive("dt", dt, "s")
    horizon = check_option_int("horizon", horizon, 1, LIMITS["horizon"])
    check_option_positive("v_max", v_max, "m/s", infinite_ok=True)
    check_option_positive("omega_max", omega_max, "rad/s", infinite_ok=True)
    check_option_flag("constrained", constrained)
    iterations = check_option_int("iterations", iterations, 1, LIMITS["iterations"])

    def step(gains, state, q, reference, t):
        times = t + dt * jnp.arange(horizon, dtype=jnp.result_type(t, float))
        refs = jax.vmap(reference.sample)(times)
        e = robot_frame_error(q, jnp.stack([refs.x[0], refs.y[0], refs.phi[0]]))
        A, B = error_model(refs.v, refs.omega, dt)
        P, c = quadratic_program(gains, predict(A, B), jnp.stack(e))  # the prediction's (3,)
        U = jnp.linalg.solve(P, c)
        u_ff = jnp.stack([refs.v * cos(e[2]), refs.omega], -1).reshape(-1)
        limit = jnp.tile(jnp.array([v_max, omega_max], u_ff.dtype), horizon)
        if constrained:
            U = box_qp(P, c, -limit - u_ff, limit - u_ff, U, iterations)
        u = jnp.clip(u_ff[:2] + U[:2], -limit[:2], limit[:2])
        return command_like(q, u[0], u[1]), state

    return Controller(stateless_init, step, MPCGains(), dt=dt, check=_check_mpc, pose="soa")
