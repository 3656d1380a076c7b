"""What a tuning run reports: ``result.json``, the printed table, the paired validation study
of book vs tuned gains, and the figures ``convergence.png`` and ``trajectories.png``.

``result.json``::

    controller, example, method, free      the law, its set-up, the tuner, the free gains
    selected, selection                    "tuned" or "book"; why each candidate checked was
                                            refused (a hard goal unmet on the paired study,
                                            a significant regression), or that none met the
                                            goals better than the book's on validation
    goals                                  per goal: {goal, kind, threshold, book, tuned,
                                            book_ci, tuned_ci, book_normalised,
                                            tuned_normalised, met}, on the paired study's
                                            scenarios
    candidate_gains                        the rejected candidate's gains (when "book")
    conditions                             the scenario conditions trained and studied under
    gains, book_gains                      {free gain: value}, the result and the book's
    all_gains                              every field of the tuned gains
    train, validation                      {"book" | "tuned": {n_scenarios, n_diverged,
                                            mean, cvar, worst}} of the scenario costs
    study                                  the paired Monte Carlo study on held-out scenarios:
                                            {n_scenarios, seed, criteria, book, tuned
                                            (each montecarlo.headline: success, late-error
                                            percentiles, ...), success_difference {mean, ci,
                                            significance}, warnings}
    history                                [{phase, iteration, loss, validation, candidate}]
    wall_time_s, config
"""

from __future__ import annotations

import jax
import numpy as np

from diffwmr import montecarlo, scenarios
from diffwmr.files import save_figure
from diffwmr.montecarlo.stats import quantile_ci, wilson

from . import goals, objectives
from .problem import on_host
from .verdicts import nothing_meets, p99_regression, paired_p95, points


class PairedCheck:
    """Candidates against the book's gains on ``[validation] n_scenarios``
    held-out scenarios of the tuning distribution (scenarios ``0 …`` of the run's seed, which
    the tuner never saw; the validation set when ``n_scenarios = 0``), judged by the config's
    criteria. The book's run is made once; ``check(tuned)`` returns ``(comparison, rows)``:
    the :func:`diffwmr.montecarlo.paired_comparison` dict (``None`` without a study) and the
    goals' rows (:func:`tuning.goals.table`) with each value's 95 % interval (Wilson for
    rates, order statistics for the percentile, normal for means)."""

    def __init__(self, settings, problem, progress=False):
        run = settings.run
        self.problem, self.progress = problem, progress
        self.n = run.n_check
        self.study = None
        if self.n == 0:
            batch, self.n_rows = problem.sets.validation, run.n_validation
        else:
            self.study = montecarlo.Study(
                settings.setup, settings.spec, self.n, run.seed, settings.criteria, 8192, None
            )
            self.book = self.study(settings.setup.gains, progress)
            batch = scenarios.sample(settings.spec, settings.setup, run.seed, self.n)
            self.n_rows = self.n
        self.batch = batch
        self.book_quantities = self._quantities(settings.setup.gains)

    def _quantities(self, gains):
        return list(on_host(self.problem.values(gains, self.batch)[1]))

    def __call__(self, tuned):
        settings = self.problem.settings
        comparison = None
        if self.study is not None:
            comparison = montecarlo.paired_comparison(self.book, self.study(tuned, self.progress))
        per = {"book": self.book_quantities, "tuned": self._quantities(tuned)}
        values = {
            who: goals.exact_values(settings.goals, settings.objective, settings.criteria, q, d)
            for who, (q, d) in per.items()
        }
        rows = goals.table(settings.goals, values["book"], values["tuned"], self.n_rows)
        for row in rows:
            for who, (q, d) in per.items():
                row[f"{who}_ci"] = _interval(row["goal"], q, d, settings.criteria, self.n_rows)
        return comparison, rows


def gains_record(gains):
    """``{field: array}`` of a gains NamedTuple, a nested one (a residual law's ``base``) as a
    nested dict: ``result.json``'s ``all_gains``, read back by
    :func:`diffwmr.validation.gains_from`."""
    return {
        k: gains_record(v) if hasattr(v, "_fields") else np.asarray(v)
        for k, v in gains._asdict().items()
    }


def report(settings, problem, design, history, wall, comparison):
    """The ``result.json`` dict (see the module docstring)."""
    param, setup, objective, sets = problem.param, problem.setup, problem.objective, problem.sets
    tuned = param.gains_of(design)
    stats = {}
    cost = goals.QUANTITIES.index("cost")
    for name, batch in (("train", sets.train), ("validation", sets.validation)):
        stats[name] = {}
        for who, gains in (("book", setup.gains), ("tuned", tuned)):
            q, diverged = on_host(problem.values(gains, batch)[1])
            stats[name][who] = objectives.summary(q[:, cost], diverged, objective)
    run = settings.run
    result = {
        "controller": run.controller,
        "example": run.example,
        "method": run.method,
        "free": list(param.names),
        "gains": param.free_values(design),
        "book_gains": param.free_values(param.template),
        "all_gains": gains_record(tuned),
        **stats,
        "conditions": run.conditions,
        "conditions_from": run.config.get("conditions_from", {}),
        "setup": run.setup_record,
        "feasibility": run.infeasible,
        "study": None,
        "history": history,
        "wall_time_s": wall,
        "config": run.config,
    }
    if comparison is not None:
        result["study"] = {
            "n_scenarios": run.n_check,
            "seed": run.seed,
            "criteria": problem.settings.criteria._asdict(),
            "book": comparison["a"],
            "tuned": comparison["b"],
            "success_difference": {
                "mean": comparison["success"]["mean"],
                "ci": comparison["success"]["ci"],
                "significance": montecarlo.significance(*comparison["success"]["ci"]),
            },
            "p95_late_error_difference": comparison.get("p95_late_error"),
            "warnings": montecarlo.regressions(comparison, "the book gains", "the tuned gains"),
        }
    return result


def _interval(goal, q, diverged, criteria, n):
    """A goal value's 95 % interval over ``n`` scenarios (``None`` where it has none)."""
    column = lambda name: q[:, goals.QUANTITIES.index(name)]
    if goal == "success":
        late = column("late_error") <= criteria.tolerance
        if criteria.judges_heading:
            late &= column("late_heading") <= criteria.heading_tolerance
        return list(wilson(int(np.sum(late & ~diverged)), n))
    if goal == "diverged":
        return list(wilson(int(np.sum(diverged)), n))
    if goal == "late_p95":
        _, lo, hi = quantile_ci(np.where(diverged, np.inf, column("late_error")), 0.95)
        return [lo, hi]
    if goal in ("ise", "effort", "smoothness", "saturation_time"):
        x = np.where(diverged, 0.0, column(goal))
        half = 1.96 * np.std(x, ddof=1) / np.sqrt(n) if n > 1 else np.inf
        return [float(np.mean(x) - half), float(np.mean(x) + half)]
    return None


def rejections(comparison, rows):
    """Why tuned gains must not be returned (empty: they may): a hard goal unmet on the
    paired study (success no lower than the book's means its point estimate; a hard goal the
    book's gains miss as well rejects only tuned gains that miss it by more), or a
    significant regression in success, late error or divergence."""

    def refused(row):
        book_misses = row["book_normalised"] > 1.0 + goals.SLACK
        no_worse = row["tuned_normalised"] <= row["book_normalised"] + goals.SLACK
        return row["kind"] == "hard" and not row["met"] and not (book_misses and no_worse)

    out = [
        f"hard goal {r['goal']} not met on the paired study: tuned {_fmt(r['tuned'], 4)} "
        f"against the threshold {_fmt(r['threshold'], 4)} (book {_fmt(r['book'], 4)})"
        for r in rows
        if refused(r)
    ]
    if comparison is not None and montecarlo.significant_regression(comparison):
        out += montecarlo.regressions(comparison, "the book gains", "the tuned gains")
    if comparison is not None:
        out += [s for s in (nothing_meets(comparison), p99_regression(comparison)) if s]
    return out


def format_goals(result):
    """A plain-text table of the goals: kind, threshold, book and tuned values, met."""
    rows = [("goal", "kind", "threshold", "book", "tuned", "met")]
    for r in result.get("goals") or []:
        rows.append(
            (
                r["goal"],
                r["kind"],
                "–" if r["threshold"] is None else _fmt(r["threshold"], 4),
                _with_ci(r["book"], r.get("book_ci")),
                _with_ci(r["tuned"], r.get("tuned_ci")),
                ("yes" if r["met"] else "NO")
                + ("" if r["kind"] == "hard" else f" ({_fmt(r['tuned_normalised'], 3)} of book)"),
            )
        )
    return _columns(rows)


def _with_ci(value, ci):
    if ci is None:
        return _fmt(value, 4)
    return f"{_fmt(value, 4)} [{_fmt(ci[0], 4)}, {_fmt(ci[1], 4)}]"


def _columns(rows):
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines = [
        "  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_table(result):
    """A plain-text table: book vs tuned gains, costs, divergence and the validation study."""
    aggregate = result["config"]["objective"]["aggregate"]
    rejected = "candidate_gains" in result  # the columns then show the rejected candidate
    rows = [("", "book", "candidate (rejected)" if rejected else "tuned")]
    shown = result["candidate_gains"] if rejected else result["gains"]
    for name in result["free"]:
        rows.append((name, _fmt(result["book_gains"][name]), _fmt(shown[name])))
    for part in ("train", "validation"):
        book, tuned = result[part]["book"], result[part]["tuned"]
        rows.append((f"{part} cost ({aggregate})", _fmt(book[aggregate]), _fmt(tuned[aggregate])))
        rows.append(
            (
                f"{part} diverged",
                f"{book['n_diverged']} of {book['n_scenarios']}",
                f"{tuned['n_diverged']} of {tuned['n_scenarios']}",
            )
        )
    study = result["study"]
    if study is not None:
        n = study["n_scenarios"]
        rows.append(
            (
                f"study success ({n} scenarios)",
                *(montecarlo.format_success(study[w]) for w in ("book", "tuned")),
            )
        )
        for label, key in (("p95", "p95_late_error"), ("p99", "p99_late_error")):
            rows.append(
                (
                    f"study {label} late error [m]",
                    *(_with_ci(study[w][key], study[w][f"{key}_ci"]) for w in ("book", "tuned")),
                )
            )
        for label, key in (("diverged", "n_diverged"), ("ending reversed", "n_reversed")):
            rows.append((f"study {label}", *(str(study[w][key]) for w in ("book", "tuned"))))
    text = _columns(rows)
    if study is not None:
        diff = study["success_difference"]
        lo, hi = diff["ci"]
        text += (
            f"\npaired success difference (tuned − book): {points(diff['mean'])} "
            f"[{points(lo)}, {points(hi)}] points, {diff['significance']}"
        ) + paired_p95(study.get("p95_late_error_difference"))
        verdict = nothing_meets({"a": study["book"], "b": study["tuned"]})
        if verdict:
            return text + "\n\n" + verdict

    if result.get("goals"):
        text += "\n\n" + format_goals(result)
    selected = result.get("selected")
    if selected is not None:
        why = "; ".join(result.get("selection") or [])
        text += f"\n\nselected: {selected}" + (f" ({why})" if why else "")
    return text


def _soft_or_nan(score):
    """The largest soft goal of an exact goal score, NaN when a hard goal is unmet."""
    decoded = goals.decode(score)
    return decoded["max_soft"] if decoded["feasible"] else float("nan")


SHOWN_ENTRIES = 8  # the table shows a gain array up to this size entry by entry


def _fmt(value, digits=6):
    if value is None:
        return "–"
    if isinstance(value, (list, tuple, np.ndarray)):
        flat = np.ravel(np.asarray(value, float))
        if flat.size > SHOWN_ENTRIES:  # a learned law's weights: their size and norm
            return f"{flat.size} entries, |w| = {np.linalg.norm(flat):.{digits}g}"
        return "[" + ", ".join(_fmt(v, digits) for v in flat) + "]"
    return f"{float(value):.{digits}g}"


def plots(out, problem, tuned, result, check):
    """``convergence.png`` (the training loss per iteration; the validated candidates' largest
    soft goal relative to the book's, the returned one starred; linear axes) and
    ``trajectories.png`` (book vs tuned on the book gains' three worst scenarios by late error
    of the paired ``check``'s: paths and position error over time)."""
    from diffwmr.plot import _pyplot

    plt = _pyplot()
    history = result["history"]
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(12, 4.2))
    for phase, label, color in (
        ("pso", "swarm: best's largest soft goal (train; NaN: a hard goal unmet)", "C1"),
        ("gradient", "gradient: surrogate (largest soft goal + penalty, train)", "C0"),
    ):
        # both on the book = 1 scale: the swarm's exact score decoded, the surrogate as is
        shown = (lambda r: _soft_or_nan(r["loss"])) if phase == "pso" else (lambda r: r["loss"])
        points = [(r["iteration"], shown(r)) for r in history if r["phase"] == phase]
        if points:
            ax_loss.plot(*zip(*points), color=color, label=label)
        checks = [
            (r["iteration"], r["validation"]["max_soft"])
            for r in history
            if r["phase"] == phase and r["validation"] is not None and r["validation"]["feasible"]
        ]
        if checks:
            ax_val.plot(*zip(*checks), "o-", ms=4, color=color, mfc="white", label=phase)
        unmet = [
            r["iteration"]
            for r in history
            if r["phase"] == phase
            and r["validation"] is not None
            and not r["validation"]["feasible"]
        ]
        if unmet:
            ax_val.plot(
                unmet, [1.0] * len(unmet), "x", color=color, label=f"{phase}: hard goal unmet"
            )
    ax_val.axhline(1.0, color="k", ls="--", lw=1, label="book gains")
    chosen = result.get("selected_iteration")
    if chosen is not None:
        record = history[chosen - 1]
        ax_val.plot(
            chosen, record["validation"]["max_soft"], "*", ms=14, color="C3", label="returned"
        )
    ax_loss.axhline(1.0, color="k", ls="--", lw=1, label="book gains")
    ax_loss.set(
        xlabel="iteration (generation, then gradient step)",
        ylabel="training loss (book = 1)",
    )
    ax_val.set(
        xlabel="iteration",
        ylabel="largest soft goal on validation (book = 1)",
        title=f"selected: {result.get('selected')}",
    )
    ax_loss.set_title(f"Tuning {result['controller']} (example {result['example']})")
    for ax in (ax_loss, ax_val):
        ax.ticklabel_format(axis="y", style="plain", useOffset=False)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "convergence.png")

    setup = problem.setup
    q, diverged = check.book_quantities
    late = q[:, goals.QUANTITIES.index("late_error")]  # what success judges
    picks = np.argsort(np.where(diverged, np.inf, late))[-3:][::-1]  # the book gains' worst
    chosen = _take(check.batch, picks)
    runs = {  # on the host: indexing device arrays is a program an index
        who: jax.device_get(scenarios.replay(setup, gains, chosen))
        for who, gains in (("book", setup.gains), ("tuned", tuned))
    }
    fig, (ax_path, ax_err) = plt.subplots(1, 2, figsize=(13, 5.2))
    t = np.arange(setup.steps + 1) * setup.dt
    from diffwmr.plot import reference_path

    ref = reference_path(setup.reference, t)
    ax_path.plot(ref[:, 0], ref[:, 1], color="0.6", lw=2.5, alpha=0.6, label="reference (nominal)")
    for j, i in enumerate(picks):
        for who, style in (("book", "--"), ("tuned", "-")):
            rollout, err = runs[who]
            q, e = np.asarray(rollout.q[j]), np.asarray(err[j])
            label = f"scenario {i}, {who}"
            ax_path.plot(q[:, 0], q[:, 1], style, color=f"C{j}", lw=1.2, label=label)
            ax_err.plot(t, np.maximum(e, 1e-6), style, color=f"C{j}", lw=1.2, label=label)
        ax_path.plot(q[0, 0], q[0, 1], "o", color=f"C{j}")
    ax_path.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="paths (dots: starts)")
    ax_path.grid(alpha=0.3)
    ax_path.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3)
    criteria = problem.settings.criteria
    ax_err.axhline(criteria.tolerance, color="k", ls=":", lw=1)
    ax_err.axvline(criteria.settle_time, color="k", ls="-.", lw=1)
    ax_err.text(
        criteria.settle_time,
        criteria.tolerance,
        " success: below the dotted line after the dash-dotted one",
        fontsize=7,
        va="bottom",
    )
    ax_err.set(
        xlabel="t [s]",
        ylabel="position error [m]",
        yscale="log",
        title="position error: book (dashed) vs tuned (solid)",
    )
    ax_err.grid(alpha=0.3, which="both")
    ax_err.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3)
    tuned_text = ", ".join(f"{k} = {_fmt(v, 4)}" for k, v in result["gains"].items())
    fig.suptitle(
        f"{result['controller']}, tuned {tuned_text}: "
        "the book gains' 3 worst scenarios of the paired check (by late error)",
        fontsize=10,
    )
    fig.tight_layout()
    save_figure(fig, out / "trajectories.png")


@jax.jit
def _take(batch, indices):
    """The scenarios ``indices`` of a batch, in one program (not one a leaf)."""
    return jax.tree_util.tree_map(lambda x: x[indices], batch)
