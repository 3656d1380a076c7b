"""Trajectory tracking (book 3.3) against closed forms, the book's examples and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffwmr as dw
from diffwmr import book, metrics
from diffwmr.controllers import make
from diffwmr.controllers.tracking import TrackingGains
from diffwmr.references import RefSample


class Frozen:
    """A reference that holds one sample: constant ``v_ref, ω_ref`` for linearisation."""

    def __init__(self, ref):
        self.ref = ref

    def sample(self, t):
        return self.ref


def error_dynamics(controller, gains, v_ref, omega_ref):
    """``ė = f(e)`` of the closed loop (book 3.3 error model) with frozen feedforward."""
    z = jnp.zeros(())
    ref = RefSample(z, z, z, v_ref + z, omega_ref + z, z, z, z, z)

    def f(e):
        # A robot at pose q with ref pose 0 has robot-frame error e: q = -R(φ)ᵀ(e_x, e_y), φ = -e_φ
        phi = -e[2]
        c, s = jnp.cos(phi), jnp.sin(phi)
        q = jnp.stack([-(c * e[0] - s * e[1]), -(s * e[0] + c * e[1]), phi])
        u, _ = controller.step(gains, controller.init(gains, q, None), q, Frozen(ref), 0.0)
        v, w = u[0], u[1]
        return jnp.stack(
            [w * e[1] - v + v_ref * jnp.cos(e[2]), -w * e[0] + v_ref * jnp.sin(e[2]), omega_ref - w]
        )

    return f


@pytest.mark.parametrize("v_ref, omega_ref", [(0.3, 0.0), (0.2, 0.8), (0.15, -1.5)])
@pytest.mark.parametrize("zeta, g", [(0.9, 85.0), (1.5, 20.0)])
def test_linear_law_linearised_poles_match_the_book(v_ref, omega_ref, zeta, g):
    f = error_dynamics(make("linear_tracking"), TrackingGains(zeta, g), v_ref, omega_ref)
    A = np.asarray(jax.jacobian(f)(jnp.zeros(3)))
    a = np.sqrt(omega_ref**2 + g * v_ref**2)
    root = a * np.sqrt(complex(zeta**2 - 1))
    expected = np.array([-2 * zeta * a, -zeta * a + root, -zeta * a - root])
    got = np.linalg.eigvals(A)
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(expected), rtol=1e-9)


def second_half_position_error(setup, rollout):
    e = np.asarray(metrics.errors(rollout, setup.reference).position)
    return e[len(e) // 2 :].max()


def test_example_3_9_tracks_the_figure_eight():
    setup = book.example("3.9")
    assert setup.steps == 910 and setup.dt == 0.033
    r = setup.run()
    assert second_half_position_error(setup, r) < 5e-3


def test_schedule_gain_checks_name_the_gain():
    ctrl = make("linear_tracking")
    with pytest.raises(ValueError, match="zeta"):
        ctrl.check(TrackingGains(zeta=-0.1))
    with pytest.raises(ValueError, match="g"):
        dw.simulate(
            dw.DiffDrive(),
            ctrl,
            TrackingGains(g=0.0),
            jnp.zeros(3),
            book.example("3.9").reference,
            dt=0.033,
            steps=2,
        )
