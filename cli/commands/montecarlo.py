"""``diffwmr montecarlo``: a Monte Carlo robustness study of one or two gain sets
(:mod:`diffwmr.montecarlo`): summary.json, metrics.npz, comparison.json and plots."""

from __future__ import annotations

import contextlib
import sys
import tempfile
from pathlib import Path

from ..common import (
    add_setup_flags,
    check_out,
    describe_actuator,
    describe_conditions,
    given_scenario_keys,
    remove,
    seed,
    setup_flags,
)

HELP = "Monte Carlo robustness study: summary.json, metrics.npz, plots"


def configure(p):
    from diffwmr.montecarlo import PRESETS

    source = p.add_mutually_exclusive_group()
    source.add_argument("--config", help="TOML study config (tables study, scenarios, criteria)")
    source.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="a built-in study of Example 3.9 under the standard conditions (default: "
        "'default', 100 000 scenarios; 'quick': 2000)",
    )
    p.add_argument(
        "--scenarios",
        metavar="FILE",
        help="TOML file whose [scenarios] and [criteria] replace the config's (the same "
        "file diffwmr tune --scenarios reads)",
    )
    p.add_argument(
        "--gains",
        action="append",
        metavar="RESULT.json",
        help="gains from a tuning result.json; give it twice to compare two gain sets on the "
        "same scenarios",
    )
    p.add_argument(
        "--compare",
        action="store_true",
        help="compare the book gains with the one --gains on the same scenarios",
    )
    p.add_argument(
        "--model",
        metavar="MODEL.json",
        help="an identified plant (diffwmr identify) as the nominal plant",
    )
    p.add_argument(
        "--controller",
        metavar="NAME",
        help="the law to study (default: the config's, else the one the --gains result was "
        "tuned for, else the example's)",
    )
    p.add_argument(
        "--example",
        metavar="N",
        help="the book's set-up to study (default: the config's, else the --gains result's, "
        "else 3.9)",
    )
    p.add_argument(
        "--mismatch-from-std",
        type=float,
        metavar="K",
        help="with --model: the plant mismatch is ±K σ of the identified parameters",
    )
    add_setup_flags(p)
    p.add_argument(
        "--other-setup",
        action="store_true",
        help="study --gains results on a set-up other than the one they were tuned for "
        "(a warning names the differences; without it they are refused)",
    )
    p.add_argument("--n", type=int, help="number of scenarios (overrides the config)")
    p.add_argument("--seed", type=seed, help="seed (overrides the config)")
    p.add_argument("--out", default="out/montecarlo", help="output directory")
    p.add_argument(
        "--force", action="store_true", help="write into an --out that holds another run's files"
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the study from --out's checkpoint (the same config, seed and gains)",
    )
    p.add_argument("--no-plots", action="store_true", help="skip fan.png and metrics.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--replay", metavar="WORST.json", help="re-simulate a diffwmr falsify result's scenarios"
    )
    from diffwmr import distributed

    distributed.add_flags(p)


FILES = (
    "summary.json",
    "summary_2.json",
    "comparison.json",
    "metrics.npz",
    "metrics_2.npz",
    "fan.png",
    "metrics.png",
    "checkpoint",
)
"""A study's files, the summaries first: ``--force`` removes them in this order, so that a
summary never outlives its metrics; a new study writes them in the reverse order."""


def run(args):
    """Build the study from the config or preset and the flags, run each gain set on the
    same scenarios, write and print the summaries; Ctrl-C: exit 130, the chunks kept."""
    if args.replay:  # diffwmr falsify's scenarios (diffwmr_cli.commands.falsify.replay)
        from .falsify import replay

        return replay(args.replay)
    from diffwmr import distributed

    distributed.initialize(args)  # before any JAX computation
    import jax

    from diffwmr import config as cfg
    from diffwmr import montecarlo as mc
    from diffwmr.files import lock, read_json

    given = args.gains or []
    if len(given) > 2 or (args.compare and len(given) != 1):
        raise ValueError("give --gains once (with --compare: book vs those) or twice (A vs B)")
    tuned = {g: read_json(g, "tuning result") for g in given}
    _same_setups(tuned)
    if args.config:
        raw = cfg.load_toml(args.config)
    elif tuned and args.preset is None:  # the set-up the result was tuned for
        raw = mc.config.from_result(next(iter(tuned.values())))
    else:
        raw = mc.PRESETS[args.preset or "default"]
    raw = {**raw, "setup": {**(raw.get("setup") or {}), **setup_flags(args)}}
    config = _law_to_study(mc.config.resolve(raw), raw, args, tuned)
    tables = cfg.scenarios_file(args.scenarios) if args.scenarios else None
    scenarios_file = cfg.load_toml(args.scenarios) if tables else None
    explicit = _explicit_keys(raw, tuned if not args.config else {}, scenarios_file)
    model = _model(args, tuned)
    study = mc.study_from_config(config, tables, model, args.mismatch_from_std, explicit)
    _check_tuned_for(study, tuned, args.other_setup)
    for sentence in study.infeasible:
        print(f"warning: {sentence} (--allow-infeasible)", file=sys.stderr)
    for flag in ("n", "seed"):
        if getattr(args, flag) is not None:
            study = study._replace(**{flag: getattr(args, flag)})
    # labels say what each set is, and tell two results apart (even of one path)
    marks = [""] if len(given) == 1 else [" A", " B"]
    names = [f"tuned gains{mark} ({g})" for mark, g in zip(marks, given)]
    runs = {name: mc.load_gains(g, study) for name, g in zip(names, given)}
    if args.compare or not runs:
        runs = {"book gains": study.setup.gains, **runs}
    out = Path(args.out)
    first = jax.process_index() == 0
    # the per-scenario results stay on disk (process 0: in --out; the others: their temp
    # directory), so that host memory does not grow with --n
    engine = mc.Study(
        study.setup,
        study.spec,
        study.n,
        study.seed,
        study.criteria,
        study.chunk_size,
        None,
        store=out if first else tempfile.gettempdir(),
    )
    gains = {label: engine.gains(g) for label, g in runs.items()}
    identity = {"config": mc.config.resolve(config), "scenarios": tables}
    if first:
        from diffwmr.validation import check_disk

        check_out(out, FILES, args.force, args.resume)
        need = len(gains) * mc.study.disk_need(engine.n, -(-engine.n // engine.chunk))
        check_disk(f"the files of a study of {engine.n} scenarios", need, out)
    with lock(out) if first else contextlib.nullcontext():
        if first and args.force and not args.resume:
            remove(out, FILES)
        results = {}
        try:
            for k, (label, g) in enumerate(gains.items()):
                results[label] = engine(
                    g,
                    progress=not args.no_progress,
                    checkpoint=out / "checkpoint" / str(k + 1),
                    identity=identity,
                )
        except KeyboardInterrupt:
            print(
                f"interrupted: every finished chunk is saved in {out / 'checkpoint'}; "
                "continue with --resume",
                file=sys.stderr,
            )
            raise SystemExit(130) from None
        if first:
            _write_study(args, study, engine, identity, gains, results, out)


def _explicit_keys(raw, tuned, scenarios_file):
    """The ``[scenarios]`` keys the user gave, which win over the model's conditions: those
    of the config ``raw`` (less those a ``tuned`` result's study config took from its model)
    and every key of the ``--scenarios`` file."""
    explicit = given_scenario_keys(raw)
    for result in list(tuned.values())[:1]:  # the result's model-derived conditions stay
        sources = result.get("conditions_from") or {}
        explicit -= {k for k, v in sources.items() if str(v).startswith("model")}
    return explicit | given_scenario_keys(*([scenarios_file] if scenarios_file else []))


def _model(args, tuned):
    """The identified plant to study: ``--model``'s, else the one the ``--gains`` result
    was tuned for (its ``config.model``), else none."""
    from diffwmr import identified

    if args.model:
        return identified.load_model(args.model)
    for path, result in tuned.items():
        model = (result.get("config") or {}).get("model")
        if isinstance(model, dict):
            return identified.from_dict(model, f"{path}: config.model")
    return None


def _options(result):
    config = result.get("config") if isinstance(result.get("config"), dict) else {}
    return config.get("controller_options") or {}


def _same_setups(tuned):
    """Refuse two results tuned for different set-ups, laws or factory options (naming the
    difference): a comparison runs both on one set-up."""
    from diffwmr import montecarlo as mc

    if len(tuned) != 2:
        return
    (pa, a), (pb, b) = tuned.items()
    found = []
    for key in ("controller", "example"):
        if a.get(key) != b.get(key):
            found.append(f"{key}: {a.get(key)!r} vs {b.get(key)!r}")
    if _options(a) != _options(b):
        found.append(f"controller_options: {_options(a)} vs {_options(b)}")
    if isinstance(a.get("setup"), dict) and isinstance(b.get("setup"), dict):
        found += mc.config.setup_differences(a["setup"], b["setup"])
    if found:
        raise ValueError(
            f"{pa} and {pb} were tuned for different set-ups ({'; '.join(found)}); "
            "compare results of one set-up, or study each on its own"
        )


def _check_tuned_for(study, tuned, other_setup):
    """Refuse (or, with ``--other-setup``, warn) where the study's set-up is not the one a
    ``--gains`` result was tuned for, naming each difference."""
    from diffwmr import montecarlo as mc

    for path, result in tuned.items():
        record = result.get("setup")
        found = []
        if isinstance(record, dict):
            found = mc.config.setup_differences(record, study.record)
        if not found:
            continue
        message = (
            f"{path} was tuned for another set-up than this study's ({'; '.join(found)})"
        )
        if not other_setup:
            raise ValueError(message + "; drop the flags that change it, or pass --other-setup")
        print(f"warning: {message}", file=sys.stderr)


def _law_to_study(config, raw, args, tuned):
    """The resolved study ``config`` with the law and set-up to study: ``--controller`` and
    ``--example`` where given, else the config's own (``raw``: as written), else those the
    ``tuned`` results (``{path: result.json}``) were tuned for, with their law's options."""
    from diffwmr import montecarlo as mc

    study = dict(config["study"])
    written = raw.get("study") if isinstance(raw.get("study"), dict) else {}
    for key in ("controller", "example"):
        if getattr(args, key) is not None:
            study[key] = getattr(args, key)
        elif key not in written and any(key in r for r in tuned.values()):
            for path, result in tuned.items():
                if not isinstance(result.get(key), str):
                    raise ValueError(f"{path}: {key} must be a string, got {result.get(key)!r}")
            values = {r[key] for r in tuned.values()}
            if len(values) > 1:
                raise ValueError(
                    f"the --gains results were tuned for different {key}s "
                    f"({', '.join(sorted(values))}); choose one with --{key}"
                )
            path, result = next(iter(tuned.items()))
            study[key] = result[key]
            if key == "controller" and "controller_options" not in written:
                tuning = result.get("config")
                options = tuning.get("controller_options") if isinstance(tuning, dict) else None
                study["controller_options"] = options if isinstance(options, dict) else None
    return mc.config.resolve({**config, "study": study})


def _write_study(args, study, engine, identity, gains, results, out):
    """Write a study's files: metrics, comparison and plots first, the summaries last — a
    summary is never next to missing or partial metrics."""
    import jax

    from diffwmr import montecarlo as mc
    from diffwmr.files import save_npz, write_json
    from diffwmr.montecarlo.resume import fingerprint

    name = f"{study.setup.name} ({study.controller_name})"
    summaries = {}
    for k, (label, result) in enumerate(results.items()):
        suffix = "" if k == 0 else f"_{k + 1}"
        save_npz(
            out / f"metrics{suffix}.npz",
            index=range(result.n_scenarios),
            success=result.success,
            diverged=result.diverged,
            **result.metrics,
        )
        summaries[out / f"summary{suffix}.json"] = {
            "setup": study.setup.name,
            "controller": study.controller_name,
            "gains_from": label,
            "gains": gains[label]._asdict(),
            "devices": jax.device_count(),
            "processes": jax.process_count(),
            "fingerprint": fingerprint(engine, gains[label], identity),
            "seconds": result.seconds,
            "conditions": study.conditions,
            "conditions_from": study.conditions_from,
            "setup_record": study.record,
            "feasibility": study.infeasible,
        } | result.summary()
    comparison = None
    if len(results) == 2:
        (label_a, a), (label_b, b) = results.items()
        comparison = mc.paired_comparison(a, b)
        write_json(out / "comparison.json", {"label_a": label_a, "label_b": label_b} | comparison)
    if not args.no_plots:
        mc.plot_studies(
            {label: (results[label], gains[label]) for label in results},
            study.setup,
            study.spec,
            out,
            study=f"{study.n} scenarios of {name}",
        )
    if study.conditions is not None:
        print("conditions: " + describe_conditions(study.conditions, study.conditions_from))
    print(describe_actuator(study.setup))
    for (path, summary), (label, result) in zip(summaries.items(), results.items()):
        write_json(path, summary)
        lo, hi = summary["success_ci"]
        print(
            f"{label}: {result.n_scenarios} scenarios of {name} in {result.seconds:.1f} s on "
            f"{jax.device_count()} device(s): success {summary['success_rate']:.2%} "
            f"[{lo:.2%}, {hi:.2%}], {summary['n_failures']} failures "
            f"({summary['n_diverged']} diverged)"
        )
    if comparison is not None:
        print(describe_comparison(comparison, label_a, label_b))
    print(f"wrote {out}")


def describe_comparison(comparison, label_a, label_b):
    """The printed lines of a paired comparison: the success difference in percentage points
    with its interval, each side's 95th-percentile late error with its interval, diverged and
    reversed runs, a warning for every headline metric that got worse (the 99th percentile's
    too), and, when neither set succeeds in 1 % of the scenarios, that no set meets the
    criteria (no verdict)."""
    from diffwmr_tuning.verdicts import nothing_meets, p99_regression, paired_p95

    from diffwmr import montecarlo as mc

    diff = comparison["success"]
    lo, hi = diff["ci"]
    ha, hb = comparison["a"], comparison["b"]

    def p95(h):
        ci = h.get("p95_late_error_ci") or [None, None]
        shown = "" if None in ci else f" [{ci[0]:.4g}, {ci[1]:.4g}]"
        return f"{h['p95_late_error']:.4g} m{shown}"

    lines = [
        f"paired comparison ({diff['n_pairs']} scenarios): success {label_b} − {label_a} = "
        f"{100 * diff['mean']:+.2f} [{100 * lo:+.2f}, {100 * hi:+.2f}] points "
        f"({mc.significance(lo, hi)}){paired_p95(comparison.get('p95_late_error'))}; "
        f"p95 late error {p95(ha)} vs {p95(hb)}; diverged "
        f"{ha['n_diverged']} vs {hb['n_diverged']}; ending reversed "
        f"{ha['n_reversed']} vs {hb['n_reversed']}"
    ]
    for sentence in mc.regressions(comparison, label_a, label_b):
        lines.append(f"warning: {sentence}")
    tail = p99_regression(comparison, label_b)
    if tail:
        lines.append(f"warning: {tail}")
    verdict = nothing_meets(comparison, label_a, label_b)
    if verdict:
        lines.append(verdict)
    return "\n".join(lines)
