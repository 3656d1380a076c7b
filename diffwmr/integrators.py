"""One-step integrators of ``q̇ = f(q, u)`` with the input held over the step (zero-order hold)."""

from __future__ import annotations


def euler(f, q, u, dt):
    """Forward Euler, the book's integration: ``q + dt f(q, u)`` (order 1)."""
    return q + dt * f(q, u)


def rk4(f, q, u, dt):
    """Classical Runge–Kutta of order 4 with ``u`` held constant over the step."""
    k1 = f(q, u)
    k2 = f(q + 0.5 * dt * k1, u)
    k3 = f(q + 0.5 * dt * k2, u)
    k4 = f(q + dt * k3, u)
    return q + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


INTEGRATORS = {"euler": euler, "rk4": rk4}


def get_integrator(name):
    """The integrator called ``name``; a ValueError lists the valid names otherwise."""
    try:
        return INTEGRATORS[name]
    except (KeyError, TypeError):
        raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {name!r}") from None
