"""Tuning configs: a declaration in diffwmr's config layer (:mod:`diffwmr.config`) and the
presets.

Config (every key optional; the defaults are the ``default`` preset)::

    seed = 0                            # scenarios, swarm and split are fixed by it
    controller = "linear_tracking"      # a name in diffwmr.controllers.REGISTRY
    example = "3.9"                     # the book's set-up: the nominal scenario, book gains
    pole_design = "none"                # feedback_linearization: "wn_zeta", "wn_zeta_tied",
                                        # or "locations"
    [controller_options]                # keyword arguments of the controller's factory
    [gains]                             # the free gains (or pole-design fields) and bounds;
    zeta = { lo = 0.1, hi = 10.0, scale = "log" }   # default: the law's tunable gains
    [scenarios]                         # n_train, n_validation and the distribution table
    n_train = 1000                      # that diffwmr montecarlo reads too; each key
    n_validation = 500                  # defaults to the standard conditions
    [criteria]                          # success and divergence (as montecarlo's)
    [goals]                             # tuning.goals.Goals: hard goals, soft = [...]
    [objective]                         # the "cost" goal's weights and aggregate
    [validation]                        # the paired study after tuning: n_scenarios, and
    candidates = 3                      # how many of the best candidates it may check
    [tuner]
    method = "hybrid"                   # "pso", "gradient" ("adam"), "hybrid" (swarm, gradient)
    checkpoint_every = 10               # iterations (generations or steps); 0: phase ends only
    [tuner.pso]                         # particles, generations, chunk, inertia, cognitive,
    particles = 24                      # social, max_speed, boundary ("reflect" or "clip")
    [tuner.gradient]                    # steps, learning_rate, clip_norm, chunk, patience,
    window = 0                          # truncated back-propagation (steps; 0: none)

Every count has an upper bound (:data:`LIMITS`) and the memory a run needs is estimated
before anything is allocated (:func:`tuning.problem.prepare`).
"""

from __future__ import annotations

import copy
import hashlib
import json

import jax.numpy as jnp

from diffwmr import config as cfg

from . import goals, gradient, objectives, parametrize, pso

METHODS = ("pso", "gradient", "adam", "hybrid")
"""``adam`` names the gradient phase by its optimiser (optax Adam after gradient-norm
clipping): the same run as ``gradient``."""

LIMITS = {"scenarios": 10**6, "particles": 4096, "iterations": 10**6}
"""Upper bounds of the counts: scenarios per set, swarm particles, generations or steps."""


def _objective_schema():
    defaults = objectives.Objective()
    schema = {
        name: cfg.number(getattr(defaults, name), 0)
        for name in objectives.Objective._fields
        if name not in ("u_max", "aggregate", "alpha", "bound", "settle_time")
    }
    # the default weighs what a study judges: the largest error after the settle time (its
    # CVaR at 0.9 is least near the gains of the best success rate), the ISE breaks ties
    schema["ise_position"] = cfg.number(0.1, 0)
    schema["ise_heading"] = cfg.number(0.001, 0)
    schema["late_error"] = cfg.number(10.0, 0)
    # from when late_error counts, and when a scenario diverged: the criteria's unless given
    schema["settle_time"] = cfg.number(None, 0, unit="s; default: criteria.settle_time")
    schema["u_max"] = cfg.vector(2, low=0, strict=True)
    schema["aggregate"] = cfg.text("cvar", objectives.AGGREGATES)
    schema["alpha"] = cfg.number(0.9)  # in [0, 1): checked with the objective
    schema["bound"] = cfg.number(None, 0, strict=True, unit="m; default: criteria.bound")
    return schema


def _goals_schema():
    defaults = goals.Goals()
    limit = lambda unit: cfg.number(None, 0, strict=True, unit=unit + "; absent: no goal")
    return {
        "success": cfg.number_or_text("book", 0.0, 1.0, ("book", "none")),
        "diverged": cfg.number_or_text(0.0, 0.0, 1.0, ("none",)),
        "late_p95": limit("m"),
        "saturation_time": limit("s"),
        "effort": limit("m²/s + rad²/s"),
        "soft": cfg.texts(list(defaults.soft), goals.SOFT),
        "alpha": cfg.number(defaults.alpha, 0.0, 1.0),
    }


def _count(default, limit, low=1):
    return cfg.integer(default, low, limit)


_PSO = pso.PSOParams()

SCHEMA = {
    "seed": cfg.integer(0, 0, cfg.SEED_LIMIT - 1),
    "controller": cfg.text("linear_tracking"),
    "example": cfg.text("3.9"),
    "controller_options": cfg.table({}),
    "model": cfg.table(),  # an identified plant (model.json's contents): the nominal plant
    "setup": cfg.SETUP,  # the user's set-up: dt, duration, q0, reference, integrator
    "conditions_from": cfg.table({}),  # [scenarios] key → where it came from (printed)
    "gains": cfg.table(),
    "pole_design": cfg.text("none", ("none",) + parametrize.POLE_DESIGNS),
    "scenarios": {
        "n_train": _count(1000, LIMITS["scenarios"]),
        "n_validation": _count(500, LIMITS["scenarios"]),
        **cfg.SCENARIOS,
    },
    "criteria": cfg.CRITERIA,
    "goals": _goals_schema(),
    "objective": _objective_schema(),
    "validation": {
        "n_scenarios": _count(1000, LIMITS["scenarios"], low=0),
        # the validation's best candidates, best first, checked on the paired study until
        # one passes (tuning.report.rejections); none passes: the book's gains
        "candidates": _count(3, LIMITS["iterations"]),
    },
    "tuner": {
        "method": cfg.text("hybrid", METHODS),
        "checkpoint_every": _count(10, LIMITS["iterations"], low=0),
        "pso": {
            "particles": _count(24, LIMITS["particles"], low=2),
            "generations": _count(20, LIMITS["iterations"]),
            "chunk": _count(5, LIMITS["iterations"]),
            "inertia": cfg.number(_PSO.inertia, -1.0, 1.0),
            "cognitive": cfg.number(_PSO.cognitive, 0),
            "social": cfg.number(_PSO.social, 0),
            "max_speed": cfg.number(_PSO.max_speed, 0, strict=True),
            "boundary": cfg.text("reflect", pso.BOUNDARIES),
        },
        "gradient": {
            "steps": _count(gradient.GradientSettings().steps, LIMITS["iterations"]),
            "learning_rate": cfg.number(gradient.GradientSettings().learning_rate, 0, strict=True),
            "clip_norm": cfg.number(gradient.GradientSettings().clip_norm, 0, strict=True),
            "chunk": _count(gradient.GradientSettings().chunk, LIMITS["iterations"]),
            "patience": _count(gradient.GradientSettings().patience, LIMITS["iterations"], 0),
            "window": _count(0, LIMITS["iterations"], 0),  # truncated BPTT, steps (0: none)
        },
    },
}

PRESETS = {
    # every [scenarios] and [criteria] key defaults to the standard conditions
    "default": {},
    # a laggy robot (the standard conditions with a delay of 6 steps, 0.2 s), where the
    # book's gains are measurably off the optimum; the soft goal: the failure rate
    "quick": {
        "scenarios": {"n_train": 200, "n_validation": 200, "delay": [6, 6]},
        "goals": {"soft": ["success"]},
        "validation": {"n_scenarios": 1000},
        "tuner": {
            "checkpoint_every": 5,
            "pso": {"particles": 12, "generations": 8, "chunk": 4},
            "gradient": {"steps": 10, "chunk": 5, "learning_rate": 0.1},
        },
    },
}


def resolve(config):
    """Check ``config`` (a dict, e.g. parsed TOML or a run's ``config.json``) against
    :data:`SCHEMA` and fill in the defaults; ValueError naming the key at fault."""
    return cfg.resolve(config, SCHEMA)


def load_config(path=None, preset=None):
    """The resolved config of a TOML file, of a preset (``default``, ``quick``), or the default.

    Raises:
        ValueError: unknown preset, unreadable TOML, unknown keys or wrong types.
    """
    if path is not None and preset is not None:
        raise ValueError("give either a config file or a preset, not both")
    if path is not None:
        return resolve(cfg.load_toml(path))
    preset = "default" if preset is None else preset
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    return resolve(copy.deepcopy(PRESETS[preset]))


def with_scenarios(config, tables):
    """``config`` with the ``[scenarios]`` distribution and ``[criteria]`` of a scenarios file
    (:func:`diffwmr.config.scenarios_file`) in place of its own (its counts are kept)."""
    config = copy.deepcopy(config)
    if "scenarios" in tables:
        counts = {k: config["scenarios"][k] for k in ("n_train", "n_validation")}
        config["scenarios"] = {**tables["scenarios"], **counts}
    if "criteria" in tables:
        config["criteria"] = tables["criteria"]
    return resolve(config)


def with_model(config, model, k=3.0, explicit=(), path=None):
    """``config`` tuned for an identified plant (``model``: a ``model.json``'s contents, read
    from ``path``): the nominal plant, and the conditions a study of it is run under
    (:func:`diffwmr.identified.conditions`: ±max(k σ, 0.5 %) mismatch, the identified delay,
    the identified pose noise) — except the ``[scenarios]`` keys the user gave
    (``explicit``), which win; ``conditions_from`` records which came from the model."""
    from diffwmr import identified

    plant = identified.from_dict(model, "model")
    config = copy.deepcopy(config)
    dt = config["setup"]["dt"] or book_dt(config["example"])
    integrator = config["setup"]["integrator"] or cfg.DEFAULT_INTEGRATOR
    config["model"] = model
    config["setup"]["model"] = None if path is None else str(path)
    config["scenarios"], sources = cfg.model_conditions(
        config["scenarios"], plant, dt, k, integrator, explicit
    )
    config["conditions_from"] = sources
    return resolve(config)


def book_dt(example):
    """The sampling time (s) of the book's ``example``."""
    from diffwmr import book

    return book.closed_loop_example(example, "example").dt


def conditions(config):
    """The scenario conditions of a resolved config (its ``[scenarios]`` without the
    counts), as printed and recorded in ``result.json``."""
    return {k: v for k, v in config["scenarios"].items() if k not in ("n_train", "n_validation")}


def config_hash(config):
    """A digest of the resolved config and the float precision (checkpoints must match it)."""
    text = json.dumps({"config": config, "dtype": str(jnp.result_type(float))}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
