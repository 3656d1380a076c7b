"""The leaderboard's run: tune every law (:func:`tuning.run.tune`), study book vs tuned gains
on the same held-out scenarios (:func:`diffwmr.montecarlo.compare`), sweep each stress axis
alone, and write ``DIR/leaderboard.json`` (see :func:`experiment`)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from diffwmr import config as cfg
from diffwmr import montecarlo
from diffwmr.files import dumps, write_atomic, write_json
from diffwmr.validation import gains_from
from tuning import run as tuning_run

from . import config as lb_config

Z95 = 1.959963984540054


def tuning_config(exp, law):
    """The resolved :mod:`tuning.config` of one ``law`` of the experiment ``exp``: the same
    scenarios, goals and budget for all (a law's own ``tuning`` entries replace the budget's:
    a learned law trains by gradient alone, on more scenarios)."""
    from diffwmr import book

    tuning = exp["tuning"] | law.get("tuning", {})
    raw = {
        "seed": exp["seed"],
        "controller": law.get("controller", book.example(law["example"]).controller.name),
        "example": law["example"],
        "controller_options": law.get("controller_options", {}),
        "pole_design": law.get("pole_design", "none"),
        "scenarios": {
            "n_train": tuning["n_train"],
            "n_validation": tuning["n_validation"],
            **exp["scenarios"],
        },
        "goals": exp["goals"],
        "validation": {"n_scenarios": tuning["validation_study"]},
        "tuner": tuning["tuner"],
    }
    if "gains" in law:
        raw["gains"] = law["gains"]
    return tuning_run.resolve(raw)


def law_name(law, setup):
    return f"{setup.controller.name} ({law['example']})"


def _mean_ci(values):
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    if values.size < 2:
        return {"mean": float(values.mean()) if values.size else None, "ci": [None, None]}
    mean, half = float(values.mean()), Z95 * float(values.std(ddof=1)) / math.sqrt(values.size)
    return {"mean": mean, "ci": [mean - half, mean + half]}


def stress_metrics(result):
    """A study's numbers, each with its 95 % interval: success rate (Wilson), the p95 and
    p99 late error (from the settle time on) and the whole run's p95 largest error (order
    statistics), mean RMS late error and time in saturation (normal), the diverged count
    (Wilson interval of its rate), the runs that end tracking in reverse."""
    head = montecarlo.headline(result)
    n = result.n_scenarios
    return {
        "n_scenarios": n,
        "success_rate": head["success_rate"],
        "success_ci": head["success_ci"],
        "p95_late_error_m": head["p95_late_error"],
        "p95_late_error_ci": head["p95_late_error_ci"],
        "p99_late_error_m": head["p99_late_error"],
        "p99_late_error_ci": head["p99_late_error_ci"],
        "rms_late_error_m": _mean_ci(result.metrics["late_rms_error"]),
        "n_reversed": head["n_reversed"],
        "p95_max_error_m": head["p95_max_error"],
        "p95_max_error_ci": head["p95_max_error_ci"],
        "rms_error_m": _mean_ci(result.metrics["rms_error"]),
        "saturation_time_s": _mean_ci(result.metrics["saturation_time"]),
        "n_diverged": head["n_diverged"],
        "diverged_rate_ci": list(montecarlo.wilson(head["n_diverged"], n)),
    }


def improvement(comparison):
    """Tuned minus book on the same scenarios: success rate, RMS late error and time in
    saturation (paired mean differences with 95 % intervals), the p95 late error's ratio and
    whether tuned lies beyond book's interval (a significant regression)."""
    metrics = comparison["metrics"]
    a, b = comparison["a"]["p95_late_error"], comparison["b"]["p95_late_error"]
    lo, hi = comparison["a"]["p95_late_error_ci"]
    return {
        "success_rate": {k: comparison["success"][k] for k in ("mean", "ci")},
        "rms_late_error_m": {k: metrics["late_rms_error"][k] for k in ("mean", "ci")},
        "saturation_time_s": {k: metrics["saturation_time"][k] for k in ("mean", "ci")},
        "p95_late_error_ratio": b / a if math.isfinite(a) and a > 0 else None,
        "p95_late_error_worse": bool(b > hi),
        "p95_late_error_better": bool(b < lo),
        "regressions": montecarlo.regressions(comparison, "the book gains", "the tuned gains"),
    }


def sweep(exp, setup, gains, n):
    """Success rate and p95 late error of each gain set along each stress axis alone:
    ``{axis: {"values", "book"|"tuned": {"success_rate", "p95_late_error_m"}}}``."""
    out = {}
    for axis in lb_config.AXES:
        values = exp["sweeps"][axis]
        curves = {who: {"success_rate": [], "p95_late_error_m": []} for who in gains}
        for value in values:
            table = cfg.resolve(lb_config.sweep_table(exp["scenarios"], axis, value), cfg.SCENARIOS)
            spec = cfg.scenario_spec(table, setup)
            criteria = cfg.criteria(cfg.resolve({}, cfg.CRITERIA))
            study = montecarlo.Study(setup, spec, n, exp["stress"]["seed"], criteria, n, None)
            for who, g in gains.items():
                head = montecarlo.headline(study(g))
                curves[who]["success_rate"].append(head["success_rate"])
                curves[who]["p95_late_error_m"].append(head["p95_late_error"])
        out[axis] = {"values": list(values), **curves}
    return out


def replay_inputs(exp, law, row):
    """``(setup, spec, gains)`` of a law and its row: what :func:`figures.paths` replays."""
    settings = tuning_run.prepare(tuning_config(exp, law))
    setup = settings.setup
    tuned = gains_from(row["tuned_all_gains"], setup.gains)
    return setup, settings.spec, {"book": setup.gains, "tuned": tuned}


def law_row(exp, law, out, log):
    """Tune one law, then its stress study, sweeps and worst scenarios: one leaderboard row."""
    config = tuning_config(exp, law)
    settings = tuning_run.prepare(config)
    setup, spec = settings.setup, settings.spec
    name = law_name(law, setup)
    tic = time.perf_counter()
    where = out / "tuning" / name.split()[0]
    # a law tuned before the row was lost (killed in its stress study) resumes where it was
    resume = (where / "checkpoint.npz").exists()
    result = tuning_run.tune(config, where, resume=resume, progress=False, figures=False)
    log(f"{name}: tuned in {time.perf_counter() - tic:.0f} s, selected {result['selected']}")
    gains = {"book": setup.gains, "tuned": gains_from(result["all_gains"], setup.gains)}
    slow = law.get("slow", False)
    stress = exp["stress"]
    n = stress["n_scenarios_slow" if slow else "n_scenarios"]
    tic = time.perf_counter()
    book_run, tuned_run, comparison = montecarlo.compare(
        setup,
        spec,
        gains["book"],
        gains["tuned"],
        n=n,
        seed=stress["seed"],
        criteria=settings.criteria,
        chunk_size=stress["chunk_size"],
    )
    log(f"{name}: stress study of {n} scenarios in {time.perf_counter() - tic:.0f} s")
    tic = time.perf_counter()
    n_sweep = exp["sweeps"]["n_scenarios_slow" if slow else "n_scenarios"]
    sweeps = sweep(exp, setup, gains, n_sweep) if n_sweep else None
    log(f"{name}: sweeps of {n_sweep} scenarios a point in {time.perf_counter() - tic:.0f} s")
    k = exp["worst_paths"]
    worst = {
        who: np.argsort(np.where(r.diverged, np.inf, r.metrics["late_max_error"]))[::-1][
            :k
        ].tolist()
        for who, r in (("book", book_run), ("tuned", tuned_run))
    }
    return {
        "law": name,
        "example": law["example"],
        "free": result["free"],
        "selected": result["selected"],
        "book": {"gains": result["book_gains"], **stress_metrics(book_run)},
        "tuned": {"gains": result["gains"], **stress_metrics(tuned_run)},
        "validation": result["validation"],
        "goals": result["goals"],
        "improvement": improvement(comparison),
        "sweeps": sweeps,
        "worst_scenarios": worst,
        "tuning_wall_time_s": result["wall_time_s"],
        "tuned_all_gains": result["all_gains"],
    }


def experiment(exp, out, log=print, only=None, partial=False):
    """Run the experiment ``exp`` (a :mod:`~experiments.leaderboard.config` dict) into ``out``:
    ``config.json``, one ``rows/<i>.json`` per law (kept: a law already done is not run
    again, so that runs over parts of ``laws`` — ``only``, a set of indices — add up), then,
    once every law has its row, ``leaderboard.json`` (one row per law: ``{law, free, book:
    {gains, metrics…}, tuned: {gains, metrics…}, improvement, …}``), the table and figures
    (:mod:`~experiments.leaderboard.figures`); ``partial``: of the laws done so far, the others
    listed under ``missing``. Returns the leaderboard dict, or ``None`` while rows are
    missing."""
    from . import figures

    out = Path(out)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    recorded = out / "config.json"
    if recorded.exists() and json.loads(recorded.read_text()) != json.loads(dumps(exp)):
        raise ValueError(f"{out} holds the rows of another config; choose another --out")
    write_atomic(recorded, dumps(exp))
    rows = []
    for i, law in enumerate(exp["laws"]):
        path = out / "rows" / f"{i}.json"
        if not path.exists() and (only is None or i in only):
            start = time.perf_counter()
            row = law_row(exp, law, out, log)
            row["wall_time_s"] = time.perf_counter() - start
            write_json(path, row)
        rows.append(json.loads(path.read_text()) if path.exists() else None)
    missing = [law for law, row in zip(exp["laws"], rows) if row is None]
    if missing and not partial:
        log(f"rows missing: {[i for i, r in enumerate(rows) if r is None]}")
        return None
    laws = [law for law, row in zip(exp["laws"], rows) if row is not None]
    rows = [row for row in rows if row is not None]
    tic = time.perf_counter()
    board = {
        "rows": rows,
        "missing": missing,
        "config": exp,
        "criteria": cfg.criteria(cfg.resolve({}, cfg.CRITERIA))._asdict(),
        "axes": lb_config.AXES,
    }
    replays = [(*replay_inputs(exp, law, row), row["worst_scenarios"])
               for law, row in zip(laws, rows)]
    settle = board["criteria"]["settle_time"]
    figures.paths(out / "paths.png", rows, replays, exp["stress"]["seed"], settle)
    figures.robustness(out / "robustness.png", rows)
    board["assembly_wall_time_s"] = time.perf_counter() - tic
    board["wall_time_s"] = sum(r["wall_time_s"] for r in rows) + board["assembly_wall_time_s"]
    write_json(out / "leaderboard.json", board)
    (out / "leaderboard.md").write_text(figures.table(board), encoding="utf-8")
    return board
