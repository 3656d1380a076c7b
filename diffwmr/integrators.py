"""One-step integrators of ``q̇ = f(q, u)`` with the input held over the step (zero-order hold).

``"exact"``, the plant in continuous time (the kinematics integrated in closed form over the
hold, the actuator's lag inside it), is :mod:`diffwmr.plant`'s.

The state ``q`` may be any pytree of arrays (an array, or a tuple of components); ``f``
returns a pytree of the same structure.
"""

from __future__ import annotations

import jax

from diffwmr.validation import check_option_choice


def _axpy(a, x, y):
    """``y + a x`` leaf by leaf."""
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def euler(f, q, u, dt):
    """Forward Euler, the book's integration: ``q + dt f(q, u)`` (order 1)."""
    return _axpy(dt, f(q, u), q)


def rk4(f, q, u, dt):
    """Classical Runge–Kutta of order 4 with ``u`` held constant over the step."""
    k1 = f(q, u)
    k2 = f(_axpy(0.5 * dt, k1, q), u)
    k3 = f(_axpy(0.5 * dt, k2, q), u)
    k4 = f(_axpy(dt, k3, q), u)
    slope = jax.tree_util.tree_map(lambda a, b, c, d: a + 2.0 * b + 2.0 * c + d, k1, k2, k3, k4)
    return _axpy(dt / 6.0, slope, q)


INTEGRATORS = {"euler": euler, "rk4": rk4}
NAMES = ["euler", "exact", "rk4"]


def get_integrator(name):
    """The integrator called ``name`` (``None`` for ``"exact"``: :mod:`diffwmr.plant`
    integrates the hold); a ValueError lists the valid names otherwise."""
    return INTEGRATORS.get(check_option_choice("integrator", name, NAMES))
