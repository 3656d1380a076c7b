"""A generic scene for every registered control law, shared by the reliability tests (issue 9).

A law registered without a scene here makes ``test_every_registered_law_has_a_scene`` fail,
so new laws are covered by the bad-input, singular-point and property tests.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax.numpy as jnp

from diffwmr.controllers import REGISTRY, make
from diffwmr.models import Ackermann, DiffDrive
from diffwmr.references import FigureEight, Pose, Waypoints

TS = 0.03


class Scene(NamedTuple):
    """A law's configuration, plant, reference and start for a short generic rollout."""

    name: str
    config: dict
    model: Any
    reference: Any
    q0: tuple
    tracking: bool = False  # follows a time-varying trajectory (feedforward in the law)

    def controller(self):
        return make(self.name, **self.config)

    @property
    def label(self):
        options = ",".join(f"{k}={v}" for k, v in self.config.items() if k != "dt")
        return f"{self.name}({options})" if options else self.name


GOAL = Pose(2.0, 1.5, 0.5)
START = (0.3, -0.2, 2.0)
EIGHT_START = (1.2, 0.8, 0.3)
POINTS = ((0.0, 0.0), (2.0, 0.0), (2.0, 1.5), (0.5, 2.0))


def _pose(name, **config):
    return Scene(name, config, DiffDrive(), GOAL, START)


def _track(name, model=None, **config):
    return Scene(name, config, model or DiffDrive(), FigureEight(), EIGHT_START, tracking=True)


SCENES = [
    Scene("constant", {}, DiffDrive(), GOAL, START),
    _track("feedforward"),
    _track("linear_tracking"),
    _track("linear_tracking", schedule="constant"),
    _track("nonlinear_tracking"),
    _track("periodic_tracking"),
    _track("four_state_tracking"),
    _track("four_state_tracking", schedule="constant"),
    _track("moving_point", model=Ackermann(d=0.1, alpha_max=math.pi / 4)),
    _track("moving_point", drive="diff"),
    _track("feedback_linearization", dt=TS),
    _track("fuzzy_tracking"),
    _track("residual", hidden=(8,)),
    _track("mpc_tracking", dt=TS),
    _track("mpc_tracking", dt=TS, constrained=True, iterations=20),
    _track("pso_tracking", dt=TS, particles=8, iterations=4),
    Scene("orientation", {}, DiffDrive(), Pose(0.0, 0.0, 1.0), START),
    Scene("orientation_pi", {"dt": TS}, DiffDrive(), Pose(0.0, 0.0, 1.0), START),
    Scene("forward_motion", {}, DiffDrive(), Pose(2.0, 1.0, 0.0), (0.0, 0.0, math.atan2(1, 2))),
    Scene("line_segments", {}, DiffDrive(), Waypoints(jnp.asarray(POINTS)), (0.2, -0.3, 0.4)),
    Scene(
        "line_segments",
        {"pid": True, "dt": TS},
        DiffDrive(),
        Waypoints(jnp.asarray(POINTS)),
        (0.2, -0.3, 0.4),
    ),
    _pose("reference_position"),
    _pose("reference_position", upgraded=True),
    Scene(
        "reference_position",
        {"drive": "ackermann", "upgraded": True},
        Ackermann(d=0.1, alpha_max=math.pi / 4),
        GOAL,
        START,
    ),
    _pose("intermediate_point"),
    _pose("intermediate_point", temperature=0.05),
    _pose("intermediate_direction"),
    _pose("line_circle", dt=TS),
    Scene("visual_servoing", {}, DiffDrive(), Pose(1.0, 0.3, 0.0), (0.0, 0.0, 0.1)),
]

#: One scene per law name (the first listed), for tests that need one per law.
FIRST = {}
for _scene in SCENES:
    FIRST.setdefault(_scene.name, _scene)

#: Laws that search by random sampling: finite, but not differentiable in their gains.
NOT_DIFFERENTIABLE = {"pso_tracking"}


def missing_scenes():
    return sorted(set(REGISTRY) - {s.name for s in SCENES})
