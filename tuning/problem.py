"""What a tuning config describes: the nominal set-up, the free gains, the objective and the
scenario sets — checked in full (:func:`prepare`) before anything is written or traced, then
built with its compiled pieces (:func:`build`, memoised by :func:`cached_problem`)."""

from __future__ import annotations

import json
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import config as cfg
from diffwmr import feasibility, identified, scenarios
from diffwmr._memo import memoised
from diffwmr.controllers.base import step_bytes
from diffwmr.montecarlo.study import criteria_for
from diffwmr.validation import check_float_range, check_memory

from . import goals, gradient, objectives, parametrize
from .config import conditions, config_hash

# Rough bytes per scenario of a batched rollout's working set (carry, noise keys, totals),
# for the memory estimate of the swarm's evaluation of every particle at once.
BYTES_PER_ROLLOUT = 2048


class SwarmSettings(NamedTuple):
    """``[tuner.pso]``: the swarm's size, length, chunking, coefficients and boundary rule
    (:mod:`tuning.pso`)."""

    particles: int
    generations: int
    chunk: int
    inertia: float
    cognitive: float
    social: float
    max_speed: float
    boundary: str


class RunSettings(NamedTuple):
    """What a run needs besides the problem: the ``seed``, the scenario counts, the paired
    check (``[validation]``: ``n_scenarios``, ``candidates``), the tuner (``method``, its
    ``phases`` in order, ``checkpoint_every``, the ``swarm`` and ``gradient`` settings), the
    law's ``controller`` and ``example`` names, the scenario ``conditions``, and, for the
    record only (``config.json``, ``result["config"]``), the resolved ``config`` (a copy)
    and its ``digest``, the ``setup_record`` (:func:`diffwmr.config.setup_record`) and the
    ``infeasible`` sentences of the feasibility check (:mod:`diffwmr.feasibility`)."""

    seed: int
    n_train: int
    n_validation: int
    n_check: int
    candidates: int
    method: str
    phases: tuple
    checkpoint_every: int
    swarm: SwarmSettings
    gradient: Any
    controller: str
    example: str
    conditions: dict
    config: dict
    digest: str
    setup_record: dict | None = None
    infeasible: list = []


PHASES = {
    "pso": ("pso",),
    "gradient": ("gradient",),
    "adam": ("gradient",),
    "hybrid": ("pso", "gradient"),
}


class Settings(NamedTuple):
    """A config turned into typed settings, the one thing a run reads after
    :func:`prepare`: the nominal ``setup`` (with the law's book gains in one float dtype),
    the free-gain ``param``, the ``objective`` (its settle time and bound the criteria's),
    the scenario ``spec``, the ``criteria`` (with the actuator's saturation levels), the
    ``goals`` and the :class:`RunSettings` ``run``."""

    setup: Any
    param: Any
    objective: Any
    spec: Any
    criteria: Any
    goals: Any
    run: RunSettings


class Problem(NamedTuple):
    """A built config: its :class:`Settings`, the scenario ``sets``, the exact goal scores
    ``train(gains)`` and ``validation(gains)`` (:func:`tuning.goals.score`), the gradient
    phase's ``surrogate(gains, step)``, and ``values(gains, batch) -> ({goal: raw value}
    (exact), (q, diverged))``, ``q`` (n, len(QUANTITIES)) every scenario's
    :func:`tuning.goals.quantities`, its objective ``cost`` among them (one program for the
    scores' constants, the report's statistics and the paired check)."""

    settings: Settings
    sets: Any
    train: Any
    validation: Any
    surrogate: Any = None
    values: Any = None

    setup = property(lambda self: self.settings.setup)
    param = property(lambda self: self.settings.param)
    objective = property(lambda self: self.settings.objective)


def prepare(config):
    """The :class:`Settings` of a resolved config: everything that needs no tracing,
    checked — the law fits the plant, bounds and objective are consistent, the counts fit in
    memory.

    Raises:
        ValueError, TypeError: naming the config key at fault and what it allows.
    """
    plant = None
    if config["model"] is not None:
        plant = identified.from_dict(config["model"], "config key model")
    setup, record = cfg.build_setup(
        config["example"],
        config["setup"],
        plant,
        config["controller"],
        config["controller_options"],
        _wheel_speed_max(config, plant),
    )
    # arrays of one dtype, so that the book's and the tuned gains share compiled functions
    dtype = jnp.result_type(float)
    setup = setup._replace(
        gains=jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), setup.gains)
    )
    if config["pole_design"] != "none":
        _check_gain_tables(config["gains"] or {})
        param = parametrize.poles(type(setup.gains), config["pole_design"], config["gains"])
    else:
        param = _free_gains(config["gains"], setup.controller, setup.gains)
    if "pso" in PHASES[config["tuner"]["method"]]:
        param.box_bounds  # noqa: B018 - the swarm needs finite bounds: refuse others now
    spec = cfg.scenario_spec(config["scenarios"], setup)
    scenarios.check(spec, setup)
    infeasible = feasibility.check(
        setup, spec.actuator, config["setup"]["feasibility"] == "warn", "tune"
    )
    criteria = criteria_for(cfg.criteria(config["criteria"]), spec, setup)
    criteria.check(setup.steps * setup.dt)
    objective = objectives.Objective(**_judged_as_criteria(config["objective"], criteria))
    objectives.check_objective(objective)
    goal_set = _goals(config["goals"])
    goals.check(goal_set, criteria.u_max, objective)
    counts = config["scenarios"]
    particles = (
        config["tuner"]["pso"]["particles"] if config["tuner"]["method"] != "gradient" else 1
    )
    law = step_bytes(setup.controller, setup.gains, setup.q0, setup.reference)  # its own arrays
    per_rollout = BYTES_PER_ROLLOUT + law
    check_memory(
        f"tuning over {counts['n_train']} scenarios with {particles} particles at once",
        per_rollout * (particles * counts["n_train"] + counts["n_validation"]),
    )
    record = record | {"limits": feasibility.limits_of(setup, spec.actuator)}
    run = _run_settings(config)._replace(setup_record=record, infeasible=infeasible)
    return Settings(setup, param, objective, spec, criteria, goal_set, run)


def _wheel_speed_max(config, plant):
    """The wheel-speed limit (rad/s) that times waypoints: ``[scenarios.actuator]``'s, else
    the identified model's (``None``: none)."""
    given = config["scenarios"].get("actuator", {}).get("wheel_speed_max")
    return given if given is not None else getattr(plant, "wheel_speed_max", None)


def _run_settings(config):
    tuner, validation = config["tuner"], config["validation"]
    return RunSettings(
        seed=config["seed"],
        n_train=config["scenarios"]["n_train"],
        n_validation=config["scenarios"]["n_validation"],
        n_check=validation["n_scenarios"],
        candidates=validation["candidates"],
        method=tuner["method"],
        phases=PHASES[tuner["method"]],
        checkpoint_every=tuner["checkpoint_every"],
        swarm=SwarmSettings(**tuner["pso"]),
        gradient=gradient.GradientSettings(**tuner["gradient"]),
        controller=config["controller"],
        example=config["example"],
        conditions=conditions(config),
        config=json.loads(json.dumps(config)),
        digest=config_hash(config),
    )


def _judged_as_criteria(table, criteria):
    """The ``[objective]`` table with its settle time and bound the criteria's: one may be
    given only if it equals the criteria's (the objective must weigh what success judges)."""
    table = dict(table)
    for key in ("settle_time", "bound"):
        own = getattr(criteria, key)
        if table[key] is not None and table[key] != own:
            raise ValueError(
                f"config key objective.{key} = {table[key]!r} differs from criteria.{key} = "
                f"{own!r}: the objective must judge what the criteria judge; set criteria.{key}"
            )
        table[key] = own
    return table


def _goals(table):
    """The :class:`tuning.goals.Goals` of a resolved ``[goals]`` table."""
    given = dict(table)
    for key in ("success", "diverged"):
        if given[key] == "none":
            given[key] = None
    given = {k: v for k, v in given.items() if v is not None or k in ("success", "diverged")}
    given["soft"] = tuple(given["soft"])
    return goals.Goals(**given)


def build(settings):
    """The :class:`Problem` of :func:`prepare` d ``settings`` (a resolved config is prepared
    here first)."""
    settings = _settings(settings)
    setup, objective, criteria, goal_set = (
        settings.setup,
        settings.objective,
        settings.criteria,
        settings.goals,
    )
    run = settings.run
    counts = {"n_train": run.n_train, "n_validation": run.n_validation}
    sets = objectives.split(settings.spec, setup, run.seed, run.n_train, run.n_validation)
    q = goals.quantities(setup, objective, criteria, criteria.u_max)
    # the gradient phase's rollouts: truncated back-propagation when [tuner.gradient] window
    window = {"truncate": run.gradient.window} if run.gradient.window else {}
    q_grad = goals.quantities(
        setup._replace(options={**setup.options, **window}), objective, criteria, criteria.u_max
    )
    sharding = scenarios.scenario_sharding()
    batches = {"train": sets.train, "validation": sets.validation}

    def per_scenario(gains, batch, q=q):  # each device simulates its share (inside a trace)
        return q(gains, scenarios.shard(batch, sharding))

    def raw(gains, batch, temperature=None):
        values, diverged = per_scenario(gains, batch)
        return goals.raw_values(goal_set, objective, criteria, values, diverged, temperature)

    def raw_and_quantities(gains, batch):
        values, diverged = per_scenario(gains, batch)
        raw_ = goals.raw_values(goal_set, objective, criteria, values, diverged)
        return raw_, (values, diverged)

    # the book's values are constants of the scores (on the host: across processes the batch
    # is sharded over devices a process cannot address, and a program cannot close over them);
    # one program gives them and, on the training set, the book's per-scenario values: the
    # surrogate's scales are the book's smooth values at the same τ (the book scores 1 there,
    # as in the exact score)
    book_of = jax.jit(raw_and_quantities)
    book, book_q = {}, None
    for name, batch in batches.items():
        book[name], quantities = on_host(book_of(setup.gains, batch))
        book_q = quantities if name == "train" else book_q

    def exact(name):
        n = counts[f"n_{name}"]

        def score(gains):
            return goals.score(
                *goals.normalised(goal_set, raw(gains, batches[name]), book[name], n)
            )

        score.__name__ = f"{name}_goal_score"  # as the trace log names it
        return score

    steps = max(run.gradient.steps, 1)

    def surrogate(gains, step):
        tau = goals.temperature(criteria.tolerance, step, steps)
        values, diverged = per_scenario(gains, batches["train"], q_grad)
        smooth = goals.raw_values(goal_set, objective, criteria, values, diverged, tau)
        reference = goals.raw_values(goal_set, objective, criteria, *book_q, tau)
        hard, soft = goals.normalised(goal_set, smooth, reference, counts["n_train"])
        return goals.surrogate_loss(hard, soft)

    return Problem(
        settings,
        sets,
        exact("train"),
        jax.jit(exact("validation")),  # one program: the swarm's checks and the candidates
        surrogate,
        book_of,
    )


def on_host(tree):
    """``tree``'s arrays as NumPy arrays, gathered from every process."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return jax.tree_util.tree_map(
        lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree
    )


def cached_problem(settings):
    """:func:`build`, memoised for the few most recent configs (with their compiled pieces);
    ``settings``: :func:`prepare` d, or a resolved config."""
    settings = _settings(settings)
    return cached(settings.run.digest, "problem", lambda: build(settings))


def _settings(settings):
    return settings if isinstance(settings, Settings) else prepare(settings)


def _free_gains(free, controller, gains):
    """The parametrization of the ``[gains]`` table, or of the law's tunable gains (its
    ``bounds`` — ``None``: unbounded — else a decade either side of the book's value, on a
    log scale)."""
    if free is None:
        bounds = dict(controller.bounds)
        free = {}
        for name in controller.tunable:
            if name in bounds and bounds[name] is None:  # unbounded (a learned law's weights)
                free[name] = {}
                continue
            if name in bounds:
                lo, hi = bounds[name]
            else:
                # the book value as written (str of a float32 is its shortest decimal)
                value = float(str(np.asarray(getattr(gains, name))[()]))
                lo, hi = value / 10, value * 10
            free[name] = {"lo": lo, "hi": hi, "scale": "log"}
    if not free:
        raise ValueError(
            f"config table [gains] must name the free gains of {controller.name} among "
            f"{list(gains._fields)}"
        )
    _check_gain_tables(free)
    return parametrize.parametrize(gains, free)


def _check_gain_tables(free):
    for key, bounds in free.items():
        if not isinstance(bounds, dict):
            raise ValueError(
                f"config key gains.{cfg.show_key(key)} must be a table {{lo, hi, scale}}"
            )
        for field in ("lo", "hi"):
            if field in bounds and not cfg.is_number(bounds[field]):
                raise ValueError(f"config key gains.{cfg.show_key(key)}.{field} must be a number")
            if field in bounds:
                check_float_range(f"config key gains.{cfg.show_key(key)}.{field}", bounds[field])


def cached(digest, name, make):
    """``make()`` memoised under ``(digest, name)``: the compiled pieces of recent configs,
    so that running (or resuming) the same config again in one process reuses them instead
    of recompiling (kept with the library's other memoised functions, diffwmr._memo)."""
    return memoised(("tuning", digest, name), make)
