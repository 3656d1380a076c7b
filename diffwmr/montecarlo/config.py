"""Monte Carlo study configs: a declaration in the config layer (:mod:`diffwmr.config`), the
built-in presets, and tuning results read as gains.

A TOML study config::

    [study]
    example = "3.9"            # the book's set-up: nominal plant, reference, horizon, gains
    controller = "linear_tracking"   # optional: another law of the registry …
    controller_options = {}          # … and its factory's options
    n_scenarios = 10000
    seed = 0
    chunk_size = 8192
    [scenarios]                # the table diffwmr tune reads too (diffwmr.config.SCENARIOS)
    q0_box = [0.3, 0.3, 2.0]
    measurement_std = [0.01, 0.01, 0.02]
    slip_std = [0.05, 0.05]
    mismatch = { L = 0.1, r = 0.05 }
    delay = [0, 6]
    [scenarios.actuator]
    u_max = [0.6, 6.0]
    [criteria]                 # success and divergence (diffwmr.config.CRITERIA)
    tolerance = 0.02
    settle_time = 5.0
    bound = 2.0
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from diffwmr import config as cfg
from diffwmr.files import read_json
from diffwmr.metrics import Criteria
from diffwmr.montecarlo.study import MAX_CHUNK, MAX_SCENARIOS
from diffwmr.scenarios import ScenarioSpec, check
from diffwmr.validation import echo, gains_from

SCHEMA = {
    "study": {
        "example": cfg.text("3.9"),
        "controller": cfg.text(),
        "controller_options": cfg.table(),
        "n_scenarios": cfg.integer(10_000, 1, MAX_SCENARIOS),
        "seed": cfg.integer(0, 0, cfg.SEED_LIMIT - 1),
        "chunk_size": cfg.integer(8192, 1, MAX_CHUNK),
    },
    "setup": cfg.SETUP,
    "scenarios": cfg.SCENARIOS,
    "actuator": cfg.optional({k: v._replace(default=None) for k, v in cfg.ACTUATOR.items()}),
    "criteria": cfg.CRITERIA,
}

PRESETS = {
    # the standard conditions (diffwmr.config.STANDARD_SCENARIOS, STANDARD_CRITERIA)
    "quick": {"study": {"example": "3.9", "n_scenarios": 2000, "seed": 0}},
    "default": {"study": {"example": "3.9", "n_scenarios": 100_000, "seed": 0}},
}


class StudyConfig(NamedTuple):
    """A study as read from a config: the set-up, its controller's registry name, the
    scenario spec, criteria, ``n``, ``seed``, ``chunk_size``, the resolved ``[scenarios]``
    table it was built from (``conditions``: printed and recorded), the set-up's ``record``
    (:func:`diffwmr.config.setup_record`), where the conditions came from
    (``conditions_from``: key → "model (...)" or "given") and the ``infeasible`` sentences of
    the feasibility check."""

    setup: Any
    controller_name: str
    spec: ScenarioSpec
    criteria: Criteria
    n: int
    seed: int
    chunk_size: int
    conditions: dict | None = None
    record: dict | None = None
    conditions_from: dict | None = None
    infeasible: list = []


def resolve(config):
    """A study config (a dict, e.g. parsed TOML) checked against :data:`SCHEMA`, defaults
    filled in; ValueError naming the first unknown key or wrong value."""
    if not isinstance(config, dict):
        raise ValueError("a Monte Carlo config must be a table")
    config = cfg.resolve(config, SCHEMA)
    old = config.pop("actuator")
    if old is not None:  # deprecated: the old place of [scenarios.actuator]
        given = {k: v for k, v in old.items() if v is not None}
        config["scenarios"]["actuator"] = {**config["scenarios"]["actuator"], **given}
    return config


def validate_config(config):
    """Raise ValueError naming the first unknown key or wrongly typed value of ``config``."""
    resolve(config)


def load_config(path):
    """Read and check a TOML study config (see the module docstring, :data:`PRESETS`)."""
    return resolve(cfg.load_toml(path))


def study_from_config(config, scenarios=None, model=None, mismatch_from_std=None, explicit=()):
    """The :class:`StudyConfig` of a config dict; ``scenarios``: the tables of a scenarios
    file (:func:`diffwmr.config.scenarios_file`) that replace the config's; ``model``: an
    identified plant (:func:`diffwmr.identified.load_model`) as the nominal plant, whose
    conditions (:func:`diffwmr.identified.conditions`: ±``mismatch_from_std`` σ of the fit,
    3 by default, the identified delay and pose noise) fill the ``[scenarios]`` keys the user
    did not give (``explicit``: those given win) — those ``diffwmr tune --model`` trains
    under. The set-up is :func:`diffwmr.config.build_setup`'s (``[setup]``)."""
    from diffwmr import feasibility

    config = resolve(config)
    config.update(scenarios or {})
    study, table = config["study"], config["setup"]
    if study["controller"] is None and study["controller_options"] is not None:
        raise ValueError("config key study.controller_options needs study.controller")
    wheel = config["scenarios"].get("actuator", {}).get("wheel_speed_max")
    if wheel is None and model is not None:
        wheel = model.wheel_speed_max
    setup, record = cfg.build_setup(
        study["example"],
        table,
        model,
        study["controller"],
        study["controller_options"],
        wheel,
        where="setup",
        options_where="study.controller_options",
        example_where="study.example",
    )
    sources = {}
    if model is not None:
        k = 3.0 if mismatch_from_std is None else mismatch_from_std
        config["scenarios"], sources = cfg.model_conditions(
            config["scenarios"], model, setup.dt, k, record["integrator"], explicit
        )
    elif mismatch_from_std is not None:
        raise ValueError("--mismatch-from-std needs --model (the identified plant and its σ)")
    spec = cfg.scenario_spec(config["scenarios"], setup)
    check(spec, setup)
    allow = table["feasibility"] == "warn"
    infeasible = feasibility.check(setup, spec.actuator, allow, "montecarlo")
    criteria = cfg.criteria(config["criteria"])
    criteria.check(setup.steps * setup.dt)
    return StudyConfig(
        setup=setup,
        controller_name=setup.controller.name,
        spec=spec,
        criteria=criteria,
        n=study["n_scenarios"],
        seed=study["seed"],
        chunk_size=study["chunk_size"],
        conditions=config["scenarios"],
        record=record | {"limits": feasibility.limits_of(setup, spec.actuator)},
        conditions_from=sources,
        infeasible=infeasible,
    )


SETUP_FIELDS = ("example", "dt", "steps", "q0", "reference", "integrator", "model")
"""The fields of a set-up record that make two set-ups different robots or tasks."""


def setup_differences(a, b):
    """The fields in which the set-up records ``a`` and ``b`` differ, as ``"field: A vs B"``
    (a file reference or model compared by its sha256)."""

    def key(record, field):
        value = record.get(field)
        if isinstance(value, dict) and "sha256" in value:
            return value["sha256"]
        if field == "q0" and value is not None:
            return [round(float(x), 6) for x in value]
        return value

    out = []
    for field in SETUP_FIELDS:
        if key(a, field) != key(b, field):
            out.append(f"{field}: {_show(a.get(field))} vs {_show(b.get(field))}")
    return out


def _show(value):
    if isinstance(value, dict):
        return value.get("path") or value.get("builtin") or value.get("sha256", "")[:12]
    return echo(value)


def from_result(result):
    """The study config of a tuning ``result.json``: its law (and factory options), example,
    ``[setup]`` table and scenario conditions — the set-up it was tuned for."""
    tuned = result.get("config") if isinstance(result.get("config"), dict) else {}
    record = result.get("setup") if isinstance(result.get("setup"), dict) else {}
    table = {k: v for k, v in (record.get("table") or {}).items() if v is not None}
    if isinstance(table.get("profile"), dict):
        table["profile"] = {k: v for k, v in table["profile"].items() if v is not None}
    out = {
        "study": {
            "example": result.get("example", "3.9"),
            "controller": result.get("controller"),
            "controller_options": tuned.get("controller_options") or {},
        },
        "setup": table,
    }
    if isinstance(result.get("conditions"), dict):
        out["scenarios"] = _drop_none(result["conditions"])
    if isinstance(tuned.get("criteria"), dict):
        criteria = dict(tuned["criteria"])
        if criteria.get("heading_tolerance", 0) is None:  # not judged (inf in TOML)
            criteria["heading_tolerance"] = math.inf
        out["criteria"] = _drop_none(criteria)
    return out


def _drop_none(table):
    return {
        k: _drop_none(v) if isinstance(v, dict) else v for k, v in table.items() if v is not None
    }


def load_gains(path, study):
    """Gains from a tuning result ``{"controller": name, "gains": {field: value}}`` (numbers
    or lists, e.g. ``mpc_tracking``'s ``R``); refuses another controller's result, unknown
    fields and non-finite values (missing fields keep the set-up's)."""
    data = read_json(path, "tuning result")
    if isinstance(data.get("all_gains"), dict):  # every field (a pole design's too)
        return gains_from(data["all_gains"], study.setup.gains, where=f"{path}: all_gains")
    if not isinstance(data.get("gains"), dict):
        raise ValueError(f'{path}: expected {{"controller": name, "gains": {{field: value}}}}')
    if data.get("controller") != study.controller_name:
        raise ValueError(
            f"{path} holds gains of controller {echo(data.get('controller'))}, but the study's "
            f"controller is {study.controller_name!r}"
        )
    return gains_from(data["gains"], study.setup.gains, where=f"{path}: gains")
