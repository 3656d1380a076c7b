"""A tuning run: a resolved config (:mod:`tuning.config`) → a results directory, with
checkpoints, exact resume, progress, and a paired validation study of the result.

The results directory receives ``config.json`` (the resolved config), ``checkpoint.npz``
(from iteration 0 on), ``result.json`` (:mod:`tuning.report`), ``convergence.png`` and
``trajectories.png``, each written atomically. The result is never worse than the book's
gains: the candidates that meet the goals better than the book's on the validation scenarios
are checked, best first, on a paired study of held-out scenarios (``[validation]``), and the
first with every hard goal met and no significant regression is returned; when none passes,
the book's gains are (``result["selected"] = "book"``). The run is its config's
:class:`~tuning.problem.Settings` (one :func:`prepare` a run) and their list of phases
(``KINDS``), each run by :func:`tuning.loop.run_phase`. A run resumed from its checkpoint
ends bit for bit where the uninterrupted run ends, even after a SIGKILL (:mod:`tuning.loop`).
A checkpoint that cannot be read, or one of another config or precision, is refused
(ValueError), never silently restarted.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr.files import dumps, write_atomic, write_json

from . import checkpoint, loop
from .config import PRESETS, SCHEMA, config_hash, load_config, resolve
from .problem import Problem, build, cached, cached_problem, prepare
from .report import PairedCheck, format_table, gains_record, plots, rejections, report

__all__ = [
    "PRESETS",
    "SCHEMA",
    "Problem",
    "build",
    "cached_problem",
    "config_hash",
    "format_table",
    "load_config",
    "prepare",
    "resolve",
    "tune",
    "write_atomic",
]


class _Bar:
    def __init__(self, total, initial, enabled):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="it", dynamic_ncols=True)

    def update(self, n, phase, cost):
        if self.bar is not None:
            self.bar.set_description("swarm" if phase == "pso" else phase)
            self.bar.set_postfix(cost=f"{cost:.6g}")
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


class PhaseKind(NamedTuple):
    """How a run makes one kind of :class:`tuning.loop.Phase` and chains it to the previous
    phase's result (``make(problem, run, key) -> (phase, starter)``; ``start(starter, best,
    space) -> state``; ``result(starter, state) -> point``, a point of ``space``;
    ``trees(best) -> state -> {label: pytree}``, what its checkpoints save)."""

    make: Callable
    start: Callable
    result: Callable
    space: str
    trees: Callable


def _gradient_start(problem, digest):
    convert = cached(digest, "theta_of_box", lambda: jax.jit(problem.param.theta_of_box))
    return lambda tuner, best, space: tuner.init(convert(best) if space == "box" else best)


KINDS = {
    "pso": lambda problem, digest: PhaseKind(
        make=lambda run, key: loop.swarm_phase(problem, run.swarm, key),
        start=lambda init, best, space: init(),
        result=lambda init, state: state.global_position,
        space="box",
        trees=lambda best: lambda s: {"pso": s},
    ),
    "gradient": lambda problem, digest: PhaseKind(
        make=lambda run, key: loop.gradient_phase(problem, run.gradient),
        start=_gradient_start(problem, digest),
        result=lambda tuner, state: tuner.result(state)[0],
        space="theta",
        trees=lambda best: lambda s: {"result": best, "gradient": s},
    ),
}


def tune(config, out, resume=False, progress=True, callback=None, figures=True, settings=None):
    """Run the tuning described by a resolved ``config`` and write the results to ``out``.

    Args:
        config: a resolved config (:func:`load_config` / :func:`resolve`); it is read once,
            by :func:`prepare`, and the run reads only the settings after that.
        out: results directory (created).
        resume: continue from ``out/checkpoint.npz``; refuses a corrupt or foreign checkpoint.
        progress: show progress bars (tuning, then the validation study).
        callback: ``callback(phase, iteration)`` after every chunk (e.g. to stop a run).
        figures: write ``convergence.png`` and ``trajectories.png`` (batch runs may skip them).
        settings: the config's :func:`prepare` d settings, if the caller has them (a config
            is prepared once a run).

    Returns:
        The result dict that is written to ``out/result.json``.

    Raises:
        KeyboardInterrupt: when interrupted (Ctrl-C), after saving a checkpoint if the run had
            got as far as its first one.
    """
    if settings is None:  # everything checkable is checked before anything is written or traced
        settings = prepare(config)
    del config  # from here on, only the settings
    run = settings.run
    out = Path(out)
    ckpt = out / "checkpoint.npz"
    digest = run.digest
    arrays = {}
    if resume:
        if not ckpt.exists():
            raise FileNotFoundError(f"no checkpoint {ckpt} to resume; run without --resume")
        meta, arrays = checkpoint.load(ckpt, digest)
    else:
        meta = {
            "format": checkpoint.FORMAT,
            "config_hash": digest,
            "phase": run.phases[0],
            "result": None,
            "history": [],
        }
    problem = cached_problem(settings)
    param = problem.param
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "config.json", dumps(run.config))
    total = sum(run.swarm.generations if p == "pso" else run.gradient.steps for p in run.phases)
    bar = _Bar(total, len(meta["history"]), progress)
    key = jax.random.fold_in(jax.random.key(run.seed), 7)
    start = time.perf_counter()

    def saver(phase_meta, trees_of):
        def save(progress_):
            meta.update(phase_meta, history=progress_.history)
            checkpoint.save(ckpt, meta, trees_of(progress_.state))

        return save

    def run_from(phase, label, state):
        """Run ``phase`` from the checkpoint's ``label`` state, or from ``state`` saved first
        as iteration 0 (a run killed before its first chunk can resume)."""
        if any(k.startswith(f"{label}/") for k in arrays):
            state = checkpoint.restore(ckpt, arrays, label, state)
        else:
            checkpoint.save(ckpt, {**meta, "phase": label}, phase.trees(state))
        progress_ = loop.Progress(state, meta["history"])
        save = saver({"phase": label}, phase.trees)
        return loop.run_phase(phase, progress_, save, run.checkpoint_every, bar, callback)

    # the previous phase's result: restored, else the book's gains as a gradient start
    space = meta["result"] or "theta"
    if meta["result"] is not None:
        template = np.zeros(param.size, jnp.result_type(float))
        best = checkpoint.restore(ckpt, arrays, "result", template)
    else:
        best = cached(digest, "theta", lambda: jax.jit(param.theta))(param.template)
    todo = run.phases[run.phases.index(meta["phase"]) :] if meta["phase"] != "done" else ()
    try:
        for name in todo:
            kind = KINDS[name](problem, digest)
            phase, starter = cached(digest, name, lambda: kind.make(run, key))
            phase = phase._replace(trees=kind.trees(best))
            done = run_from(phase, name, kind.start(starter, best, space))
            best, space = kind.result(starter, done.state), kind.space
            following = run.phases.index(name) + 1
            meta.update(
                result=space,
                phase=run.phases[following] if following < len(run.phases) else "done",
                history=done.history,
            )
            checkpoint.save(ckpt, meta, {"result": best})
            arrays = {}
    finally:
        bar.close()
    book_gains = param.gains_of(param.template)
    ranked, reasons = candidates(digest, problem, meta["history"], best, meta["result"])
    check = PairedCheck(settings, problem, progress)
    checked, passed = first_passing(
        ranked[: run.candidates], lambda c: check(param.gains_of(c)), reasons
    )
    # the report shows the candidate returned, else the best one refused (or the book's)
    shown, iteration, comparison, goal_rows = (
        checked[-1 if passed else 0] if checked else (param.template, None, *check(book_gains))
    )
    result = report(
        settings, problem, shown, meta["history"], time.perf_counter() - start, comparison
    )
    tuned = param.gains_of(shown if passed else param.template)
    if checked and not passed:
        result["candidate_gains"] = result["gains"]
        result["gains"] = dict(result["book_gains"])
        result["all_gains"] = gains_record(tuned)
    result |= {
        "selected": "tuned" if passed else "book",
        "selection": reasons,
        "selected_iteration": iteration if passed else None,
        "goals": goal_rows,
    }
    write_json(out / "result.json", result)
    if figures:
        plots(out, problem, tuned, result, check)
    return result


def first_passing(ranked, check, reasons):
    """Check ``ranked`` candidates ``[(design, iteration)]`` in order with ``check(design)``
    → ``(comparison, goal_rows)`` until one has no :func:`~tuning.report.rejections`;
    ``(checked, passed)``: ``[(design, iteration, comparison, goal_rows)]`` up to that one,
    whether the last passed. Each refusal is appended to ``reasons``."""
    checked = []
    for rank, (candidate, iteration) in enumerate(ranked):
        comparison, goal_rows = check(candidate)
        checked.append((candidate, iteration, comparison, goal_rows))
        refused = rejections(comparison, goal_rows)
        if not refused:  # never "tuned" against a violated hard goal or a regression
            return checked, True
        where = "the phase's result" if iteration is None else f"iteration {iteration}"
        reasons += [f"candidate {rank + 1} ({where}): {why}" for why in refused]
    return checked, False


def candidates(digest, problem, history, best, space):
    """The candidates that meet the goals better than the book's gains on the validation
    scenarios, best first: every validated iterate (the swarm's bests, the gradient's
    iterates) and the phase's result; ``([(design, iteration)], reasons)``, the iteration of
    the history record (``None`` for the phase's result), and why there is none."""
    param = problem.param
    to_design = {
        "box": cached(digest, "design_box", lambda: jax.jit(param.design_from_box)),
        "theta": cached(digest, "design_theta", lambda: jax.jit(param.design)),
    }
    # gains replicated over the scenario mesh, as the swarm's validated points are: one
    # compiled validation score for both
    score = lambda gains: problem.validation(jax.device_put(gains, loop.replicated()))
    spaces = {"pso": "box", "gradient": "theta"}
    found = [
        (
            r["validation"]["score"],
            to_design[spaces[r["phase"]]],
            np.asarray(r["candidate"]),
            r["iteration"],
        )
        for r in history
        if r["validation"] is not None
    ]
    if space is not None:
        # on the host, as every candidate: the phase leaves its result on its device mesh,
        # and the score would compile again for committed gains
        final, best = to_design[space], np.asarray(jax.device_get(best))
        design = jax.device_get(final(jnp.asarray(best, jnp.result_type(float))))
        found.append((float(score(param.gains_of(design))), final, best, None))
    if not found:
        return [], ["no candidate was validated"]
    book_score = float(score(param.gains_of(param.template)))
    better, seen = [], set()
    for c in sorted(found, key=lambda c: c[0]):  # a swarm's best stays best for generations
        if c[0] < book_score and (c[1], c[2].tobytes()) not in seen:
            seen.add((c[1], c[2].tobytes()))
            better.append(c)
    if not better:
        value = min(c[0] for c in found)
        return [], [
            "no candidate met the goals better than the book gains on validation (score "
            f"{value:.6g} vs {book_score:.6g})"
        ]
    # on the host, as the book's gains are: the tuners leave them committed to their device
    # mesh, and every program below would compile again for the committed gains
    to_host = lambda convert, point: jax.device_get(
        convert(jnp.asarray(point, jnp.result_type(float)))
    )
    return [(to_host(convert, point), iteration) for _, convert, point, iteration in better], []
