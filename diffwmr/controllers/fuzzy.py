"""Takagi–Sugeno fuzzy trajectory tracking (book 3.3).

With the command split ``v = v_ref cos e_φ + v_fb``, ``ω = ω_ref + ω_fb``, the robot-frame
tracking error (:func:`~diffwmr.controllers.base.robot_frame_error`) obeys the quasi-LPV model

    ``ė = A(z) e + B u_fb``,   ``A(z) = [[0, z_1, 0], [−z_1, 0, z_2], [0, 0, 0]]``,
    ``B = [[−1, 0], [0, 0], [0, −1]]``,

(up to the terms ``ω_fb e_y``, ``−ω_fb e_x``, small near zero error) with the premise
variables ``z_1 = ω_ref`` and ``z_2 = v_ref sin e_φ / e_φ``. Sector nonlinearity covers each
``z_j ∈ [z_j,min, z_j,max]`` exactly by ``z_j = M_j,min z_j,min + M_j,max z_j,max`` with
``M_j,max = (z_j − z_j,min)/(z_j,max − z_j,min)``, ``M_j,min = 1 − M_j,max``; the four vertex
models ``A_i = A(z_i)`` are blended by the normalised memberships ``h_i = M_1 M_2`` and the
parallel distributed compensation is

    ``u_fb = −Σ_i h_i(z) K_i e``.

By default each vertex gain is the linear tracking law (Example 3.9) designed for that vertex:
``−K_i e = (K_x e_x, K_y e_y + K_φ e_φ)`` with ``K_x = K_φ = 2ζ√(z_1² + g z_2²)``,
``K_y = g z_2``, which places the vertex model's poles at ``−2ζa``, ``−ζa ± a√(ζ² − 1)``,
``a = √(z_1² + g z_2²)``. Stable vertex loops are no proof for the blend: the usual
certificate is a common quadratic Lyapunov function, the LMIs of parallel distributed
compensation (Tanaka–Wang), checked by :func:`pdc_conditions` and solved by
:func:`common_lyapunov` (given gains) and :func:`pdc_design` (new gains; the optional
``cvxpy``). With ``z_2`` down to 0 none exists for any gains; with ``|e_φ| ≤ π/2``
(``premise_bounds(..., heading_error_max=π/2)``) the book's gains have one.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._math import sinc
from diffwmr.controllers.base import (
    Controller,
    heading_error_cos,
    register,
    robot_frame_error,
    stateless_init,
)
from diffwmr.controllers.tracking import gain_schedule
from diffwmr.layout import command_like
from diffwmr.references import FigureEight, sampled
from diffwmr.validation import (
    check_bounds,
    check_option_positive,
    check_range,
    check_shape,
    check_solved,
)

#: Vertex order: ``(z_1, z_2)`` = (min, min), (min, max), (max, min), (max, max).
VERTICES = ((0, 0), (0, 1), (1, 0), (1, 1))


class FuzzyGains(NamedTuple):
    """Takagi–Sugeno law: the sector bounds and one gain per vertex (all differentiable).

    Attributes:
        omega_bounds: (2,) ``[ω_ref,min, ω_ref,max]`` (rad/s).
        z2_bounds: (2,) bounds of ``v_ref sin e_φ/e_φ`` (m/s).
        K: (4, 2, 3) vertex gains in :data:`VERTICES` order, ``u_fb = −Σ h_i K_i e``.
    """

    omega_bounds: Any
    z2_bounds: Any
    K: Any


def vertex_model(omega_ref, z2):
    """The error model's ``A(z)`` (3, 3) at the premise values ``(ω_ref, z_2)``; ``B`` (3, 2)."""
    zero = jnp.zeros_like(omega_ref)
    A = jnp.stack(
        [
            jnp.stack([zero, omega_ref, zero]),
            jnp.stack([-omega_ref, zero, z2]),
            jnp.stack([zero, zero, zero]),
        ]
    )
    return A, jnp.array([[-1.0, 0.0], [0.0, 0.0], [0.0, -1.0]], A.dtype)


def vertices(gains):
    """The four vertex premise values ``(z_1, z_2)`` as a (4, 2) array."""
    w, z = jnp.asarray(gains.omega_bounds), jnp.asarray(gains.z2_bounds)
    return jnp.stack([jnp.stack([w[i], z[j]]) for i, j in VERTICES])


def memberships(omega_bounds, z2_bounds, omega_ref, z2):
    """Normalised memberships ``h_i`` (4,) of the premise ``(ω_ref, z_2)`` (sector
    nonlinearity; a premise outside its bounds is clipped onto them)."""

    def weights(z, bounds):
        lo, hi = bounds[0], bounds[1]
        m_hi = jnp.clip((z - lo) / (hi - lo), 0.0, 1.0)
        return jnp.stack([1.0 - m_hi, m_hi])

    m1 = weights(omega_ref, jnp.asarray(omega_bounds))
    m2 = weights(z2, jnp.asarray(z2_bounds))
    h = jnp.stack([m1[i] * m2[j] for i, j in VERTICES])
    return h / jnp.sum(h)


@jax.jit
def linear_vertex_gains(omega_bounds, z2_bounds, zeta=0.9, g=85.0):
    """Vertex gains of the linear law (Example 3.9) designed at each vertex: (4, 2, 3).

    ``K_i = −[[K_x, 0, 0], [0, K_y, K_φ]]`` with the gain schedule of
    :func:`~diffwmr.controllers.tracking.gain_schedule` at ``(v_ref, ω_ref) = (z_2, z_1)``;
    ``eig(A_i − B K_i) = {−2ζa, −ζa ± a√(ζ² − 1)}``, ``a = √(z_1² + g z_2²)``.
    """
    z = vertices(FuzzyGains(omega_bounds, z2_bounds, None))

    def one(zi):
        Kx, Ky, Kphi = gain_schedule(zeta, g, zi[1], zi[0])
        zero = jnp.zeros_like(Kx)
        return -jnp.stack([jnp.stack([Kx, zero, zero]), jnp.stack([zero, Ky, Kphi])])

    return jax.vmap(one)(z)


@jax.jit
def _newton_extrema(reference, t0, lo, hi, field):
    """Newton's steps on ``f'(t) = 0`` from each ``t0`` (kept in ``[lo, hi]``), ``f`` the
    reference's ``ω_ref`` (``field`` 0) or ``v_ref`` (1); returns ``f`` at the results."""

    def value(t, i):
        s = reference.sample(t)
        return jnp.where(i == 0, s.omega, s.v)

    def refine(t, a, b, i):
        slope = lambda s: jax.jvp(lambda r: value(r, i), (s,), (jnp.ones_like(s),))[1]  # noqa: E731

        def newton(_, t):
            d1, d2 = jax.jvp(slope, (t,), (jnp.ones_like(t),))
            step = jnp.where(d2 != 0, d1 / jnp.where(d2 != 0, d2, 1.0), 0.0)
            return jnp.clip(t - step, a, b)

        # a loop, not six unrolled steps: traced once (with references.sampled and the jitted vertex
        # gains, make("fuzzy_tracking") went from 3.8 to 1.5 s on a cold cache)
        return value(jax.lax.fori_loop(0, 6, newton, t), i)

    return jax.vmap(refine)(t0, lo, hi, field)


def premise_bounds(reference, T, samples=2001, heading_error_max=np.pi):
    """Sector bounds of the premise variables over a reference on ``[0, T]``.

    ``ω_ref`` ranges over its exact minimum and maximum (the best of ``samples`` samples,
    refined by Newton's steps on the reference's own derivatives within one sample spacing);
    ``z_2 = v_ref sin e_φ/e_φ`` over ``[min v_ref · sinc(e_max), max v_ref]``, the extrema
    refined alike (``sin e_φ/e_φ ∈ [sinc(e_max), 1]`` for ``|e_φ| ≤ e_max``; forward
    references). With the default ``e_max = π`` that is ``[0, max v_ref]``, where no gains
    have a common quadratic Lyapunov function (see :func:`pdc_design`); a smaller ``e_max``
    (e.g. ``π/2``) restricts the law's guarantee to heading errors within it.

    Args:
        heading_error_max: ``e_max`` (rad), in ``(0, π]``.

    Returns:
        ``(omega_bounds, z2_bounds)``, two (2,) NumPy arrays.
    """
    check_range("heading_error_max", heading_error_max, 0.0, np.pi, open_low=True, unit="rad")
    ts = np.linspace(0.0, T, samples)
    ref = sampled(reference, ts)
    series = np.stack([np.asarray(ref.omega), np.asarray(ref.v)])
    field, sign = np.array([0, 0, 1, 1]), np.array([-1.0, 1.0, -1.0, 1.0])
    k = np.argmax(sign[:, None] * series[field], axis=1)
    h = ts[1] - ts[0]
    lo, hi = np.maximum(ts[k] - h, 0.0), np.minimum(ts[k] + h, T)
    refined = np.asarray(_newton_extrema(reference, ts[k], lo, hi, field))
    # Newton may end on a saddle or the other extremum: keep whichever is more extreme
    best = sign * np.maximum(sign * refined, sign * series[field, k])
    e = heading_error_max
    sinc_max = 0.0 if e == np.pi else np.sin(e) / e
    lower = best[2] * sinc_max if best[2] > 0 else best[2]
    return best[:2], np.array([lower, best[3]])


def fuzzy_gains(reference=None, T=30.0, zeta=0.9, g=85.0, heading_error_max=np.pi):
    """:class:`FuzzyGains` for a reference on ``[0, T]`` (default: the book's figure eight
    over 30 s) with the linear-law vertex design of parameters ``zeta, g``; the premise
    range of ``z_2`` covers ``|e_φ| ≤ heading_error_max`` (:func:`premise_bounds`)."""
    reference = FigureEight() if reference is None else reference
    omega_bounds, z2_bounds = premise_bounds(reference, T, heading_error_max=heading_error_max)
    K = linear_vertex_gains(jnp.asarray(omega_bounds), jnp.asarray(z2_bounds), zeta, g)
    return FuzzyGains(omega_bounds, z2_bounds, np.asarray(K))


# --- a common quadratic Lyapunov function: the LMIs of parallel distributed compensation ---


def _vertex_models(omega_bounds, z2_bounds):
    z = np.asarray(vertices(FuzzyGains(jnp.asarray(omega_bounds), jnp.asarray(z2_bounds), None)))
    models = [vertex_model(jnp.asarray(w), jnp.asarray(v)) for w, v in z]
    return [np.asarray(A, float) for A, _ in models], np.asarray(models[0][1], float)


def _pairs():
    return [(i, i) for i in range(4)] + [(i, j) for i in range(4) for j in range(i + 1, 4)]


def pdc_conditions(omega_bounds, z2_bounds, K, P):
    """The parallel-distributed-compensation stability conditions (Tanaka–Wang) at ``P``.

    For the closed loop ``ė = Σ_i Σ_j h_i h_j (A_i − B K_j) e`` and ``V = eᵀ P e``, with
    ``G_ij = (A_i − B K_j)ᵀ P + P (A_i − B K_j)``: ``G_ii ≤ λ P`` and
    ``(G_ij + G_ji)/2 ≤ λ P`` (``i < j``) give ``V̇ ≤ λ V`` for every membership (up to the
    model's neglected ``ω_fb e`` terms). Plain NumPy: no solver is needed to check a
    certificate.

    Args:
        omega_bounds, z2_bounds: the sector bounds (:func:`premise_bounds`).
        K: (4, 2, 3) vertex gains (``u_fb = −Σ h_i K_i e``); P: (3, 3) symmetric.
    Returns:
        (10,) the largest ``λ`` (1/s) of each condition (generalised eigenvalue of the pair
        ``(G, P)``), ``(i, i)`` then ``(i < j)``; ``P > 0`` and all ``λ < 0`` make ``P`` a
        certificate of the decay ``V̇ ≤ max(λ) V``.
    """
    A, B = _vertex_models(omega_bounds, z2_bounds)
    K, P = np.asarray(K, float), np.asarray(P, float)
    P = 0.5 * (P + P.T)
    L = np.linalg.cholesky(P)  # fails unless P > 0
    Linv = np.linalg.inv(L)

    def G(i, j):
        closed = A[i] - B @ K[j]
        return closed.T @ P + P @ closed

    mats = [G(i, j) if i == j else 0.5 * (G(i, j) + G(j, i)) for i, j in _pairs()]
    return np.array([np.linalg.eigvalsh(Linv @ M @ Linv.T).max() for M in mats])


def _cvxpy():
    try:
        import cvxpy
    except ImportError as err:  # an optional extra
        raise ImportError("the LMI design needs cvxpy: pip install 'diffwmr[lmi]'") from err
    return cvxpy


def _solve(cp, constraints, objective=None):
    problem = cp.Problem(cp.Minimize(0 if objective is None else objective), constraints)
    solver = "CLARABEL" if "CLARABEL" in cp.installed_solvers() else "SCS"
    problem.solve(solver=solver)
    return problem.status == "optimal"


def common_lyapunov(omega_bounds, z2_bounds, K, decay_rate=1e-3):
    """A common ``P ≥ I`` for given vertex gains, with ``G_ij ≤ −2α P`` (the conditions of
    :func:`pdc_conditions` as an LMI in ``P``), or ``None`` when the SDP solver finds none.
    Needs the optional ``cvxpy`` (``pip install 'diffwmr[lmi]'``).

    Args:
        decay_rate: ``α`` (1/s), > 0: the certified decay ``V̇ ≤ −2αV``.
    """
    check_option_positive("decay_rate", decay_rate, "1/s")
    cp = _cvxpy()
    A, B = _vertex_models(omega_bounds, z2_bounds)
    K = np.asarray(K, float)
    P = cp.Variable((3, 3), symmetric=True)

    def G(i, j):
        closed = A[i] - B @ K[j]
        return closed.T @ P + P @ closed

    cons = [P >> np.eye(3)]
    cons += [
        (G(i, j) if i == j else 0.5 * (G(i, j) + G(j, i))) << -2.0 * decay_rate * P
        for i, j in _pairs()
    ]
    return np.asarray(P.value) if _solve(cp, cons) else None


def pdc_design(omega_bounds, z2_bounds, decay_rate=0.2):
    """Vertex gains with a common quadratic Lyapunov function (Tanaka–Wang PDC design).

    With ``X = P⁻¹``, ``M_i = K_i X``: ``X ≥ I`` and ``A_i X + X A_iᵀ − B M_j − M_jᵀ Bᵀ
    + 2αX ≤ 0`` for ``i = j``, and its mean with ``(j, i)`` for ``i < j``, while the gain
    bound ``μ`` (``[[X, M_iᵀ], [M_i, μ I]] ≥ 0``, so ``‖K_i‖² ≤ μ``) is minimised. Needs the
    optional ``cvxpy`` (``pip install 'diffwmr[lmi]'``).

    Args:
        omega_bounds, z2_bounds: the sector bounds (:func:`premise_bounds`).
        decay_rate: ``α`` (1/s), > 0: the certified decay ``V̇ ≤ −2αV``.
    Returns:
        ``(K, P)``: (4, 2, 3) vertex gains and the (3, 3) certificate ``P = X⁻¹``.
    Raises:
        ValueError: no such gains for this ``decay_rate`` (e.g. with ``z_2,min = 0`` none
            exist: at ``ω_ref = z_2 = 0`` nothing drives ``e_y``).
    """
    check_option_positive("decay_rate", decay_rate, "1/s")
    cp = _cvxpy()
    A, B = _vertex_models(omega_bounds, z2_bounds)
    X = cp.Variable((3, 3), symmetric=True)
    M = [cp.Variable((2, 3)) for _ in range(4)]
    mu = cp.Variable()

    def G(i, j):
        return A[i] @ X + X @ A[i].T - B @ M[j] - M[j].T @ B.T

    cons = [X >> np.eye(3)]
    cons += [
        (G(i, j) if i == j else 0.5 * (G(i, j) + G(j, i))) << -2.0 * decay_rate * X
        for i, j in _pairs()
    ]
    cons += [cp.bmat([[X, Mi.T], [Mi, mu * np.eye(2)]]) >> 0 for Mi in M]
    check_solved(
        f"PDC gains with a common P for decay_rate = {decay_rate!r} 1/s", _solve(cp, cons, mu)
    )
    P = np.linalg.inv(X.value)
    return np.stack([Mi.value @ P for Mi in M]), 0.5 * (P + P.T)


def _check_fuzzy(gains):
    for name in ("omega_bounds", "z2_bounds"):
        check_bounds(f"gain {name}", getattr(gains, name))
    check_shape("gain K", gains.K, (..., 4, 2, 3))


@register("fuzzy_tracking")
def fuzzy_tracking():
    """Takagi–Sugeno fuzzy tracking with parallel distributed compensation (book 3.3).

    ``u = (v_ref cos e_φ, ω_ref) − Σ_i h_i(z) K_i e`` with ``z = (ω_ref, v_ref sin e_φ/e_φ)``;
    see the module docstring. Default gains: :func:`fuzzy_gains` for the book's figure eight
    (``ζ = 0.9``, ``g = 85``).
    """

    def step(gains, state, q, reference, t):
        ref = reference.sample(t)
        e = robot_frame_error(q, ref.pose)
        h = memberships(gains.omega_bounds, gains.z2_bounds, ref.omega, ref.v * sinc(e[2]))
        # the old contract's operations on (3,) and (2,) vectors inside, for its bits (the
        # contraction and the sum done on scalars round differently)
        u_fb = -jnp.einsum("i,ijk,k->j", h, jnp.asarray(gains.K), jnp.stack(e))
        u = jnp.stack([ref.v * heading_error_cos(q, ref.pose), ref.omega]) + u_fb
        return command_like(q, u[0], u[1]), state

    return Controller(stateless_init, step, fuzzy_gains(), check=_check_fuzzy, pose="soa")
