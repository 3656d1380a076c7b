"""Proof against sampling: the falsification search (:mod:`diffwmr.falsify`) with a budget of
10 000 rollouts against the worst of 1 000 000 random scenarios (the study engine
:class:`diffwmr.montecarlo.Study`), for three laws of the book with the noise off, under the
standard conditions and under a smaller start box (±0.15 m, ±1 rad), where the failures of
3.9 and 3.10 are rare (p ≤ 1e-4); and the rollouts each needed to see a first failure.

    python -m experiments.falsify [--n 1000000] [--budget 10000]

Writes experiments/falsify_results/: RESULTS.md (the table), results.json, worst_<law>.png.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr import book
from diffwmr import config as cfg
from diffwmr import falsify as fz
from diffwmr.files import write_json
from diffwmr.montecarlo import Study

EXAMPLES = {"3.8": "feedback linearisation", "3.9": "linear", "3.10": "nonlinear"}
OUT = Path(__file__).resolve().parent / "falsify_results"


BOXES = {"standard": None, "small start box": (0.15, 0.15, 1.0)}


def conditions(setup, q0_box=None):
    """The standard conditions' box with the noise off (``q0_box``: another start box), and
    the standard criteria."""
    spec = cfg.scenario_spec(cfg.STANDARD_SCENARIOS, setup)
    spec = spec._replace(measurement_std=None, slip_std=None)
    if q0_box is not None:
        spec = spec._replace(q0_box=q0_box)
    return spec, cfg.criteria(cfg.STANDARD_CRITERIA)


def gradient_cost(setup, spec, criteria, restarts=8, repeats=5):
    """Measured seconds of a batch of ``restarts`` gradients over a batch of as many forward
    runs (both compiled first): what :data:`diffwmr.falsify.GRADIENT_COST` rounds."""
    box = fz.box(spec, setup)
    forward = fz._program(setup, box, criteria, "off")
    gradient = fz._program(setup, box, criteria, "off", 0.02)
    u = jnp.zeros((restarts, fz.dimension(box)))
    d = jnp.zeros(restarts, int)
    fields = jax.vmap(lambda u, d: fz._from_unit(box, u, d, 0))(u, d)
    fwd = lambda: jax.block_until_ready(forward(setup.gains, fields))
    grad = lambda: jax.block_until_ready(gradient(setup.gains, u, d, d))
    times = {}
    for name, f in (("forward", fwd), ("gradient", grad)):
        f()
        start = time.perf_counter()
        for _ in range(repeats):
            f()
        times[name] = (time.perf_counter() - start) / repeats
    return times["gradient"] / times["forward"]


def one_law(example, n, budget, box_name="standard"):
    setup = book.example(example)
    spec, criteria = conditions(setup, BOXES[box_name])
    start = time.perf_counter()
    study = Study(setup, spec, n, 0, criteria, 65536, None)(setup.gains)
    sampling_s = time.perf_counter() - start
    margins = np.asarray(study.metrics["margin"])
    failed = np.flatnonzero(margins < 0)
    cost = gradient_cost(setup, spec, criteria)  # a gradient counts as what it costs
    start = time.perf_counter()
    counted = max(fz.GRADIENT_COST, math.ceil(cost))
    found = fz.falsify(setup, setup.gains, spec, criteria, budget=budget, gradient_cost=counted)
    search_s = time.perf_counter() - start
    worst = found.records[0]
    return {
        "example": example,
        "law": EXAMPLES[example],
        "conditions": box_name,
        "controller": setup.controller.name,
        "n_sampled": n,
        "sampled_worst_margin": float(margins.min()),
        "sampled_failures": int(failed.size),
        "sampled_failure_rate": failed.size / n,
        "sampled_first_failure": int(failed[0]) + 1 if failed.size else None,
        "sampling_s": sampling_s,
        "budget": budget,
        "search_rollouts": found.rollouts,
        "search_worst_margin": worst["margin"],
        "search_first_failure": found.first_failure,
        "search_sample_worst_margin": found.sample_worst,
        "search_s": search_s,
        "worst": worst,
        "gradient_cost": cost,
        "gradient_counted_as": counted,
    }, (setup, spec, found)


def _cell(x):
    return "–" if x is None else f"{x}"


def table(rows):
    lines = [
        "| conditions | law | worst margin of the million (failures, rate) | first failure, sampling | "
        "search's worst margin (rollouts) | first failure, search | where (start; factors; "
        "delay) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        w = r["worst"]
        where = (
            f"({', '.join(f'{v:.3g}' for v in w['start'])}); "
            f"{', '.join(f'{k} {v:.3f}' for k, v in w['factors'].items())}; {w['delay']}"
        )
        lines.append(
            f"| {r['conditions']} | {r['example']} {r['law']} | {r['sampled_worst_margin']:.4f} "
            f"({r['sampled_failures']}, {r['sampled_failure_rate']:.1e}) | "
            f"{_cell(r['sampled_first_failure'])} | {r['search_worst_margin']:.4f} "
            f"({r['search_rollouts']}) | {_cell(r['search_first_failure'])} | {where} |"
        )
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--budget", type=int, default=10_000)
    args = parser.parse_args(argv)
    from diffwmr_cli.commands.falsify import plot_worst

    OUT.mkdir(exist_ok=True)
    rows = []
    for box_name in BOXES:
        for example in EXAMPLES:
            row, (setup, spec, found) = one_law(example, args.n, args.budget, box_name)
            rows.append(row)
            print(table([row])[-1], flush=True)
            name = f"worst_{example}{'' if box_name == 'standard' else '_small_box'}.png"
            plot_worst(setup, setup.gains, spec, found.records, "off", OUT / name)
    write_json(OUT / "results.json", {"rows": rows, "dtype": str(jnp.result_type(float))})
    costs = ", ".join(
        f"{r['example']} ({r['conditions']}) {r['gradient_cost']:.2f} → {r['gradient_counted_as']}"
        for r in rows
    )
    text = [
        "# Falsification against sampling",
        "",
        f"`python -m experiments.falsify` (n = {args.n}, budget = {args.budget}; "
        f"{jnp.result_type(float)}, CPU, noise off, standard box and criteria).",
        "",
        *table(rows),
        "",
        "Margin: the smallest normalised distance to the success criterion's limits "
        "(`diffwmr.running.margin`), negative when the run fails. Rollouts: a forward run "
        "counts 1, a gradient (forward and reverse pass) what it cost, measured here in "
        f"forward runs of the same batch ({costs}) and rounded up, at least "
        f"{fz.GRADIENT_COST}. First failure: the rollouts spent when a failing scenario was "
        "first evaluated (sampling: its index + 1 in the study).",
        "",
        "Seconds: " + ", ".join(
            f"{r['example']} ({r['conditions']}) sampling {r['sampling_s']:.0f} s, search "
            f"{r['search_s']:.0f} s"
            for r in rows
        ) + ".",
        "",
        "Figures: `worst_<example>.png` (`_small_box`: the smaller start box), the four worst "
        "runs found and their references.",
    ]  # fmt: skip
    (OUT / "RESULTS.md").write_text("\n".join(text) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
