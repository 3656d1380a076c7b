"""Tuning quality against exhaustive search: ``python -m experiments.tuning_regret``.

For each two-parameter law (Examples 3.9–3.12: ``zeta``, ``g``; feedback linearisation, 3.8,
with both axes on one pole pair: ``wn``, ``zeta``) and each condition (the standard
conditions, and a laggy robot whose actuator delay is fixed at 6 steps), the success rate
is measured on a dense log-spaced grid over the tuner's own box (``--grid`` points a side,
``--scenarios`` paired scenarios a point, seeds disjoint from the tuner's), and the tuner
(``diffwmr tune``'s swarm → gradient, goals: no divergence, success no lower than the book's,
then the least failure rate) is run once. The grid's best point, the tuned gains and the
book's are then judged again on ``--judge`` fresh scenarios (paired), so the grid's best is
not flattered by its own selection (the winner's curse of ``grid²`` noisy estimates).

Writes ``DIR/regret.json``, ``DIR/regret.md`` (the table) and ``DIR/landscape_<case>.png``
(the success landscape with the book, tuned and grid-best points marked).

``--grid-from FILE`` takes each case's grid-best point from an earlier run's ``regret.json``
instead of searching the grid again, so a larger tuner budget (``--particles``,
``--generations``, ``--n-train``, ``--n-validation``) can be judged against the same grid
on the same fresh scenarios at a fraction of the cost (no landscape is drawn then).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from diffwmr import _xla
from diffwmr.validation import gains_from

LAWS = {  # example → the law and, for 3.8, its two-parameter pole design
    "3.8": {"controller": "feedback_linearization", "pole_design": "wn_zeta_tied"},
    "3.9": {"controller": "linear_tracking"},
    "3.10": {"controller": "nonlinear_tracking"},
    "3.11": {"controller": "periodic_tracking"},
    "3.12": {"controller": "four_state_tracking"},
}
CONDITIONS = {"standard": {}, "laggy": {"delay": [6, 6]}}
GRID_SEED, JUDGE_SEED = 101, 202  # the tuner trains on scenarios 2**30 … of seed 0


def tuner_config(example, condition, args):
    """The tuning config of a case: the standard budget, goals on success."""
    return {
        **LAWS[example],
        "example": example,
        "scenarios": {
            "n_train": args.n_train,
            "n_validation": args.n_validation or args.n_train,
            **CONDITIONS[condition],
        },
        "goals": {"soft": ["success"]},
        "validation": {"n_scenarios": 0},
        "tuner": {
            "pso": {"particles": args.particles, "generations": args.generations, "chunk": 5},
            "gradient": {"steps": args.steps, "chunk": 5},
        },
    }


def run_case(example, condition, args, out):
    from diffwmr_tuning import run

    from diffwmr import montecarlo

    config = run.resolve(tuner_config(example, condition, args))
    problem = run.cached_problem(config)
    settings, param = problem.settings, problem.param
    lower, upper = (np.asarray(b, float) for b in param.box_bounds)
    axes = [np.linspace(lo, hi, args.grid) for lo, hi in zip(lower, upper)]  # log-spaced
    design_at = lambda a, b: param.design_from_box(np.asarray([a, b]))
    if args.grid_from:
        grid = _earlier_case(args.grid_from, example, condition)
        landscape, grid_s = None, grid["grid_s"]
        grid_best = param.template._replace(**grid["grid_best_gains"])
        grid_best_on_grid = grid["grid_best_on_grid"]
    else:
        study = montecarlo.Study(
            settings.setup, settings.spec, args.scenarios, GRID_SEED, settings.criteria, 8192, None
        )
        landscape = np.zeros((args.grid, args.grid))
        start = time.perf_counter()
        for i, a in enumerate(axes[0]):
            for j, b in enumerate(axes[1]):
                landscape[i, j] = float(np.mean(study(param.gains_of(design_at(a, b))).success))
        grid_s = time.perf_counter() - start
        i, j = np.unravel_index(np.argmax(landscape), landscape.shape)
        grid_best = design_at(axes[0][i], axes[1][j])
        grid_best_on_grid = float(landscape[i, j])
    start = time.perf_counter()
    result = run.tune(config, out / f"tune_{example}_{condition}", progress=False, figures=False)
    tune_s = time.perf_counter() - start
    tuned = gains_from(result["all_gains"], settings.setup.gains)
    judge = montecarlo.Study(
        settings.setup, settings.spec, args.judge, JUDGE_SEED, settings.criteria, 8192, None
    )
    judged = {
        w: judge(g)
        for w, g in (
            ("book", settings.setup.gains),
            ("tuned", tuned),
            ("grid_best", param.gains_of(grid_best)),
        )
    }
    diff = montecarlo.paired_comparison(judged["grid_best"], judged["tuned"])["success"]
    pso, grad = config["tuner"]["pso"], config["tuner"]["gradient"]
    n = config["scenarios"]["n_train"]
    validated = sum(r["validation"] is not None for r in result["history"])
    checked = 1 + config["validation"]["candidates"]  # the paired check: book + candidates
    tuner_rollouts = (pso["particles"] * pso["generations"] + grad["steps"]) * n + (
        validated + 1 + checked
    ) * config["scenarios"]["n_validation"]
    free = param.names
    case = {
        "law": LAWS[example]["controller"],
        "example": example,
        "condition": condition,
        "free": list(free),
        "grid": args.grid,
        "scenarios_per_point": args.scenarios,
        "grid_rollouts": args.grid**2 * args.scenarios,
        "tuner_rollouts": int(tuner_rollouts),
        "grid_s": grid_s,
        "tune_s": tune_s,
        "grid_best_on_grid": grid_best_on_grid,
        "book_gains": {k: float(v) for k, v in result["book_gains"].items()},
        "tuned_gains": result["gains"],
        "selected": result["selected"],
        "grid_best_gains": {k: float(v) for k, v in param.free_values(grid_best).items()},
        "judge_scenarios": args.judge,
        "success": {w: float(np.mean(r.success)) for w, r in judged.items()},
        "tuned_minus_grid_best": {"mean": diff["mean"], "ci": diff["ci"]},
        "n_validation": config["scenarios"]["n_validation"],
        "swarm": [pso["particles"], pso["generations"]],
    }
    if landscape is not None:
        case["landscape"] = landscape.tolist()  # success [i, j] at the box axes (redraws)
        case["box_axes"] = [a.tolist() for a in axes]
        _figure(out / f"landscape_{example}_{condition}.png", axes, landscape, param, case)
    return case


def _earlier_case(path, example, condition):
    """The case ``(example, condition)`` of an earlier run's ``regret.json``."""
    cases = json.loads(Path(path).read_text())["cases"]
    for case in cases:
        if (case["example"], case["condition"]) == (example, condition):
            return case
    raise SystemExit(f"{path} has no case {example} {condition}")


def _figure(path, axes, landscape, param, case):
    from diffwmr.files import save_figure
    from diffwmr.plot import _pyplot

    plt = _pyplot()
    names = case["free"]
    free = lambda a, b: param.free_values(param.design_from_box(np.asarray([a, b])))
    values = [
        np.asarray([float(free(a, axes[1][0])[names[0]]) for a in axes[0]]),
        np.asarray([float(free(axes[0][0], b)[names[1]]) for b in axes[1]]),
    ]
    fig, ax = plt.subplots(figsize=(6.4, 5))
    mesh = ax.pcolormesh(values[1], values[0], 100 * landscape, shading="nearest", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=f"success [%] ({case['scenarios_per_point']} scenarios)")
    for label, key, style in (
        ("book", "book_gains", "wo"),
        ("tuned", "tuned_gains", "r*"),
        ("grid best", "grid_best_gains", "c^"),
    ):
        ax.plot(case[key][names[1]], case[key][names[0]], style, ms=10, mec="k", label=label)
    from matplotlib.ticker import NullFormatter

    ax.set(
        xscale="log",
        yscale="log",
        xlabel=names[1],
        ylabel=names[0],
        title=f"{case['law']} ({case['example']}), {case['condition']} conditions",
    )
    for axis in (ax.xaxis, ax.yaxis):  # minor labels overlap on a box under a decade wide
        axis.set_minor_formatter(NullFormatter())
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def table(cases):
    """The Markdown table of the cases."""
    lines = [
        "| law | conditions | grid | book | grid best | tuned | tuned − grid best [95 % CI] "
        "| rollouts: tuner / grid |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in cases:
        s, d = c["success"], c["tuned_minus_grid_best"]
        lo, hi = d["ci"]
        lines.append(
            f"| {c['law']} ({c['example']}) | {c['condition']} | {c['grid']}² × "
            f"{c['scenarios_per_point']} | {s['book']:.1%} | {s['grid_best']:.1%} | "
            f"{s['tuned']:.1%} | {d['mean']:+.1%} [{lo:+.1%}, {hi:+.1%}] | "
            f"{c['tuner_rollouts']:,} / {c['grid_rollouts']:,} "
            f"({c['tuner_rollouts'] / c['grid_rollouts']:.3f}) |"
        )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/regret_results")
    p.add_argument("--examples", default="3.8,3.9,3.10,3.11,3.12")
    p.add_argument("--conditions", default="standard,laggy")
    p.add_argument("--grid", type=int, default=40)
    p.add_argument("--scenarios", type=int, default=1000)
    p.add_argument("--judge", type=int, default=5000)
    p.add_argument("--n-train", type=int, default=1000)
    # the leaderboard's budget (diffwmr tune's swarm → gradient), on 1000 training scenarios
    p.add_argument("--particles", type=int, default=12)
    p.add_argument("--generations", type=int, default=8)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--n-validation", type=int, default=0, help="0: as --n-train")
    p.add_argument("--grid-from", default=None, help="an earlier regret.json: its grid bests")
    args = p.parse_args(argv)
    _xla.use_every_core()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from diffwmr.files import write_atomic

    cases = []
    for example in args.examples.split(","):
        for condition in args.conditions.split(","):
            case = run_case(example, condition, args, out)
            cases.append(case)
            print(table([case]).splitlines()[-1], flush=True)
            record = {"args": vars(args), "cases": cases}  # each case kept as it ends
            write_atomic(out / "regret.json", json.dumps(record, indent=1))
            write_atomic(out / "regret.md", table(cases) + "\n")
    print(table(cases))
    return 0 if all(math.isfinite(c["success"]["tuned"]) for c in cases) else 1


if __name__ == "__main__":
    raise SystemExit(main())
