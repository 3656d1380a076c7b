"""Pole placement (book 3.3.3, feedback linearisation): poles → gains, differentiable.

Poles are a (n,) array, real or complex; complex poles must come in conjugate pairs so the
characteristic polynomial is real. To search over poles with gradients, parametrise them by
real numbers and build the complex array inside the differentiated function, e.g.
``conjugate_pair(re, im)``: JAX differentiates real-valued functions of real inputs through
complex intermediates, so ``jax.grad`` with respect to ``re`` and ``im`` just works.

Example:
    >>> k1, k2 = double_integrator_gains(conjugate_pair(-2.0, 1.0))  # (5, 4)
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from diffwmr.validation import is_concrete


def conjugate_pair(re, im):
    """The complex-conjugate pole pair ``re ± i·im`` as a (2,) complex array (1/s)."""
    re, im = jnp.asarray(re), jnp.asarray(im)
    return jnp.stack([re + 1j * im, re - 1j * im])


def characteristic_polynomial(poles):
    """Real coefficients ``[1, c_1, …, c_n]`` of ``∏ (s − p_i) = sⁿ + c_1 sⁿ⁻¹ + … + c_n``.

    Args:
        poles: (n,) real or complex poles; complex ones in conjugate pairs.
    Returns:
        (n+1,) real coefficients, highest power first.
    Raises:
        ValueError: ``poles`` is not 1-D, or (when concrete) its complex poles are not in
            conjugate pairs.
    """
    poles = jnp.asarray(poles)
    if poles.ndim != 1 or poles.shape[0] == 0:
        raise ValueError(f"poles must be a non-empty 1-D array, got shape {poles.shape}")
    coeffs = jnp.poly(poles)  # 1-D input: the roots' polynomial, never a matrix's eigenvalues
    if not jnp.iscomplexobj(coeffs):
        return coeffs
    if is_concrete(coeffs):
        c = np.asarray(coeffs)
        if np.any(np.abs(c.imag) > 1e-9 * np.maximum(1.0, np.abs(c.real))):
            raise ValueError(
                f"poles must be real or come in complex-conjugate pairs, got {np.asarray(poles)}"
            )
    return jnp.real(coeffs)


def double_integrator_gains(poles):
    """Gains ``(k1, k2)`` placing the poles of ``s² + k2 s + k1`` (book 3.31–3.34).

    They are the state-feedback gains of the double integrator ``z̈ = u``,
    ``u = −k1 z − k2 ż``; for poles ``−2 ± i``: ``k1 = 5``, ``k2 = 4``.

    Args:
        poles: (2,) poles (1/s), real or a conjugate pair.
    Returns:
        ``(k1, k2)`` scalars (1/s², 1/s).
    """
    poles = jnp.asarray(poles)
    if poles.shape != (2,):
        raise ValueError(f"a double integrator has 2 poles, got shape {poles.shape}")
    c = characteristic_polynomial(poles)
    return c[2], c[1]


def place(A, b, poles):
    """State-feedback gain ``K`` with ``eig(A − b K) = poles`` (Ackermann's formula).

    ``K = [0 … 0 1] C⁻¹ p(A)`` with ``C = [b, Ab, …, Aⁿ⁻¹b]`` the controllability matrix and
    ``p`` the desired characteristic polynomial. Differentiable in ``A``, ``b`` and the poles;
    meant for small single-input systems (C is ill-conditioned for large n).

    Args:
        A: (n, n) system matrix.
        b: (n,) input vector.
        poles: (n,) desired closed-loop poles, real or in conjugate pairs.
    Returns:
        (n,) gain row ``K`` for the law ``u = −K x``.
    Raises:
        ValueError: shapes disagree, or (when concrete) ``(A, b)`` is not controllable.
    """
    A, b = jnp.asarray(A), jnp.asarray(b)
    n = A.shape[0]
    if A.shape != (n, n) or b.shape != (n,) or jnp.shape(poles) != (n,):
        raise ValueError(
            f"place needs A (n, n), b (n,), poles (n,); got {A.shape}, {b.shape}, "
            f"{jnp.shape(poles)}"
        )
    columns = [b]
    for _ in range(n - 1):
        columns.append(A @ columns[-1])
    C = jnp.stack(columns, axis=1)
    if is_concrete(C) and np.linalg.matrix_rank(np.asarray(C)) < n:
        raise ValueError("(A, b) is not controllable: its controllability matrix is singular")
    coeffs = characteristic_polynomial(poles)
    eye = jnp.eye(n, dtype=A.dtype)
    p_of_A = coeffs[0] * eye
    for c in coeffs[1:]:
        p_of_A = p_of_A @ A + c * eye
    last_row_of_C_inv = jnp.linalg.solve(C.T, eye[-1])
    return p_of_A.T @ last_row_of_C_inv
