"""What a tuning run reports: ``result.json``, the printed table, the paired validation study
of book vs tuned gains, and the figures ``convergence.png`` and ``trajectories.png``.

``result.json``::

    controller, example, method, free      the law, its set-up, the tuner, the free gains
    selected                               "tuned", or "book" when the tuned gains scored no
                                            better on the validation scenarios
    gains, book_gains                      {free gain: value}, the result and the book's
    all_gains                              every field of the tuned gains
    train, validation                      {"book" | "tuned": {n_scenarios, n_diverged,
                                            mean, cvar, worst}} of the scenario costs
    study                                  the paired Monte Carlo study on held-out scenarios:
                                            {n_scenarios, seed, criteria, book, tuned
                                            (each {success_rate, success_ci, p95_max_error,
                                            p95_max_error_ci, n_diverged}), success_difference
                                            {mean, ci}, warnings}
    history                                [{phase, iteration, cost, diverged, validation}]
    wall_time_s, config
"""

from __future__ import annotations

import jax
import numpy as np

from diffwmr import montecarlo, scenarios
from diffwmr.files import save_figure

from . import objectives


def validation_study(config, problem, tuned, progress=False):
    """Book vs tuned gains on ``config["validation"]["n_scenarios"]`` held-out scenarios of
    the tuning distribution (scenarios ``0 …`` of the run's seed, which the tuner never saw),
    judged by the config's criteria; the :func:`diffwmr.montecarlo.paired_comparison` dict,
    or ``None`` for ``n_scenarios = 0``."""
    n = config["validation"]["n_scenarios"]
    if n == 0:
        return None
    settings = problem.settings
    book, tuned_result, comparison = montecarlo.compare(
        settings.setup,
        settings.spec,
        settings.setup.gains,
        tuned,
        n=n,
        seed=config["seed"],
        criteria=settings.criteria,
        progress=progress,
    )
    del book, tuned_result
    return comparison


def report(config, problem, design, history, wall, comparison):
    """The ``result.json`` dict (see the module docstring)."""
    param, setup, objective, sets = problem.param, problem.setup, problem.objective, problem.sets
    tuned = param.gains_of(design)
    stats = {}
    for name, batch in (("train", sets.train), ("validation", sets.validation)):
        stats[name] = {
            who: objectives.summary(*problem.costs(gains, batch), objective)
            for who, gains in (("book", setup.gains), ("tuned", tuned))
        }
    result = {
        "controller": config["controller"],
        "example": config["example"],
        "method": config["tuner"]["method"],
        "free": list(param.names),
        "gains": param.free_values(design),
        "book_gains": param.free_values(param.template),
        "all_gains": {k: np.asarray(v) for k, v in tuned._asdict().items()},
        **stats,
        "study": None,
        "history": history,
        "wall_time_s": wall,
        "config": config,
    }
    if comparison is not None:
        result["study"] = {
            "n_scenarios": config["validation"]["n_scenarios"],
            "seed": config["seed"],
            "criteria": problem.settings.criteria._asdict(),
            "book": comparison["a"],
            "tuned": comparison["b"],
            "success_difference": {
                "mean": comparison["success"]["mean"],
                "ci": comparison["success"]["ci"],
            },
            "warnings": montecarlo.regressions(comparison, "the book gains", "the tuned gains"),
        }
    return result


def format_table(result):
    """A plain-text table: book vs tuned gains, costs, divergence and the validation study."""
    aggregate = result["config"]["objective"]["aggregate"]
    rows = [("", "book", "tuned")]
    for name in result["free"]:
        rows.append((name, _fmt(result["book_gains"][name]), _fmt(result["gains"][name])))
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
        rows.append(("study p95 largest error [m]", *(_p95(study[w]) for w in ("book", "tuned"))))
        rows.append(("study diverged", *(str(study[w]["n_diverged"]) for w in ("book", "tuned"))))
    widths = [max(len(r[k]) for r in rows) for k in range(3)]
    lines = [
        "  ".join(c.rjust(w) if k else c.ljust(w) for k, (c, w) in enumerate(zip(r, widths)))
        for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _p95(h):
    lo, hi = h["p95_max_error_ci"]
    return f"{_fmt(h['p95_max_error'], 3)} [{_fmt(lo, 3)}, {_fmt(hi, 3)}]"


def _fmt(value, digits=6):
    if value is None:
        return "–"
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_fmt(v, digits) for v in np.ravel(value)) + "]"
    return f"{float(value):.{digits}g}"


def plots(out, problem, tuned, result):
    """``convergence.png`` (cost per iteration, validation points, the book gains' cost) and
    ``trajectories.png`` (book vs tuned on the book gains' three worst validation
    scenarios: paths and position error over time)."""
    from diffwmr.plot import _pyplot

    plt = _pyplot()
    aggregate = result["config"]["objective"]["aggregate"]
    history = result["history"]
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for phase, label, color in (
        ("pso", "swarm: best (train)", "C1"),
        ("gradient", "gradient: train", "C0"),
    ):
        points = [(r["iteration"], r["cost"]) for r in history if r["phase"] == phase]
        if points:
            ax.plot(*zip(*points), color=color, label=label)
        checks = [
            (r["iteration"], r["validation"]["cost"])
            for r in history
            if r["phase"] == phase and r["validation"] is not None
        ]
        if checks:
            ax.plot(
                *zip(*checks),
                "o",
                ms=4,
                color=color,
                mfc="white",
                label=f"{label.split(':')[0]}: validation",
            )
    ax.axhline(
        result["train"]["book"][aggregate] or np.nan,
        color="k",
        ls="--",
        lw=1,
        label="book gains (train)",
    )
    shown = [r["cost"] for r in history] + [result["train"]["book"][aggregate]]
    positive = all(c is not None and c > 0 for c in shown)  # a log axis needs every cost > 0
    ax.set(
        xlabel="iteration (generation, then gradient step)",
        ylabel=f"cost ({aggregate})",
        yscale="log" if positive else "linear",
    )
    ax.set_title(f"Tuning {result['controller']} (example {result['example']})")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    save_figure(fig, out / "convergence.png")

    setup, batch = problem.setup, problem.sets.validation
    costs, diverged = (np.asarray(x) for x in problem.costs(setup.gains, batch))
    picks = np.argsort(np.where(diverged, np.inf, costs))[-3:][::-1]  # the book gains' worst
    chosen = jax.tree_util.tree_map(lambda x: x[picks], batch)
    runs = {
        who: scenarios.replay(setup, gains, chosen)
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
        f"{result['controller']}, tuned {tuned_text}: the book gains' 3 worst validation scenarios",
        fontsize=10,
    )
    fig.tight_layout()
    save_figure(fig, out / "trajectories.png")
