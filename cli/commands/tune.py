"""``diffwmr tune``: tune a controller's gains over many scenarios
(:func:`diffwmr_tuning.run.tune`): result.json, convergence.png, trajectories.png."""

from __future__ import annotations

import contextlib
import shutil
import sys
import tempfile
from pathlib import Path

from diffwmr import distributed
from diffwmr.files import lock, read_json

from ..common import (
    add_setup_flags,
    check_out,
    describe_actuator,
    describe_conditions,
    given_scenario_keys,
    remove,
    setup_flags,
)

HELP = "tune a controller's gains over many scenarios: swarm and/or gradient"
FILES = ("result.json", "convergence.png", "trajectories.png", "checkpoint.npz", "config.json")
"""A run's files, the result first: ``--force`` removes them in this order (as montecarlo's
do), so that no file of an older run outlives an interrupted new one."""


def configure(p):
    source = p.add_mutually_exclusive_group()
    source.add_argument("--config", help="TOML tuning config (see the README)")
    source.add_argument(
        "--preset",
        help="built-in config: 'default' (Example 3.9's law, 1000 scenarios of the standard "
        "conditions) or 'quick' (a laggy robot, delay 6 steps, 200 scenarios: tuning for "
        "success where the book's gains are off the optimum); `time` a run for its duration",
    )
    p.add_argument(
        "--scenarios",
        metavar="FILE",
        help="TOML file whose [scenarios] and [criteria] replace the config's (the same file "
        "diffwmr montecarlo --scenarios reads)",
    )
    p.add_argument(
        "--model",
        metavar="MODEL.json",
        help="an identified plant (diffwmr identify) as the nominal plant to tune for, under "
        "the conditions diffwmr montecarlo --model tests: mismatch ±K σ of the fit (at least "
        "0.5 %%), the identified delay in the set-up's steps",
    )
    p.add_argument(
        "--mismatch-from-std",
        type=float,
        default=3.0,
        metavar="K",
        help="with --model: the plant mismatch in σ of the fit (default 3)",
    )
    add_setup_flags(p)
    p.add_argument("--controller", help="the law to tune (a name of diffwmr.controllers)")
    p.add_argument("--example", help="the book's set-up it runs in (e.g. 3.8)")
    p.add_argument("--out", required=True, help="results directory")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from DIR/checkpoint.npz (with no --config/--preset: DIR/config.json)",
    )
    p.add_argument(
        "--force", action="store_true", help="write into an --out that holds another run's files"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    distributed.add_flags(p)


def run(args):
    """Resolve the config (``--resume``: the saved one), check it and ``--out``, then tune
    and print the table; Ctrl-C: exit 130, the checkpoint kept."""
    distributed.initialize(args)  # before any JAX computation
    from diffwmr_tuning import config as tuning_config
    from diffwmr_tuning.run import format_table, tune

    from diffwmr import config as cfg

    saved = Path(args.out) / "config.json"
    if args.resume and args.config is None and args.preset is None and saved.exists():
        try:
            raw = read_json(saved, "saved tuning config")
        except ValueError as err:
            raise ValueError(
                f"{saved} is corrupt ({err}); resume with --config or --preset"
            ) from None
        config = tuning_config.resolve(raw)
    else:
        config = tuning_config.load_config(args.config, args.preset)
    raws = [cfg.load_toml(args.config)] if args.config else []
    if args.scenarios:
        config = tuning_config.with_scenarios(config, cfg.scenarios_file(args.scenarios))
        raws.append(cfg.load_toml(args.scenarios))
    if setup_flags(args):
        config = tuning_config.resolve(
            {**config, "setup": {**config["setup"], **setup_flags(args)}}
        )
    for key in ("controller", "example"):
        if getattr(args, key) is not None:
            config = tuning_config.resolve({**config, key: getattr(args, key)})
    if args.controller is not None and args.example is None and args.config is None:
        config = tuning_config.resolve({**config, "example": _book_example(args.controller)})
    if args.model:
        model = read_json(args.model, "model")
        config = tuning_config.with_model(
            config, model, args.mismatch_from_std, given_scenario_keys(*raws), args.model
        )
    from diffwmr_tuning.problem import prepare

    settings = prepare(config)  # every check before anything is written; once a run
    for sentence in settings.run.infeasible:
        print(f"warning: {sentence} (--allow-infeasible)", file=sys.stderr)
    import jax

    if jax.process_index() == 0:  # the others write nothing into --out
        check_out(args.out, FILES, args.force, args.resume)
    ckpt = Path(args.out) / "checkpoint.npz"
    try:
        with _results_dir(args) as out:
            result = tune(
                config, out, resume=args.resume, progress=not args.no_progress, settings=settings
            )
    except KeyboardInterrupt:
        if ckpt.exists():
            message = f"interrupted: checkpoint saved in {ckpt}; continue with --resume"
        else:
            message = "interrupted before the first checkpoint; nothing to resume"
        print(message, file=sys.stderr)
        raise SystemExit(130) from None
    if jax.process_index() != 0:  # every process has the result; process 0 reports it
        return
    print(f"{result['controller']} on example {result['example']} ({result['method']}):")
    print("conditions: " + describe_conditions(result["conditions"], result["conditions_from"]))
    print(describe_actuator(settings.setup))
    print(format_table(result))
    print(f"wrote {args.out}/result.json, convergence.png and trajectories.png")


def _book_example(controller):
    """The book example whose set-up ``controller`` comes from (its registry entry's)."""
    from diffwmr import book

    if controller not in book.LAW_EXAMPLES:
        raise ValueError(f"--controller {controller} has no book set-up of its own; give --example")
    return book.LAW_EXAMPLES[controller]


@contextlib.contextmanager
def _results_dir(args):
    """``--out``, locked, on process 0; on the others (several processes) a scratch copy of
    its checkpoint, whose files are thrown away: only process 0 writes results."""
    import jax

    if jax.process_index() == 0:
        with lock(args.out):
            if args.force and not args.resume:
                remove(args.out, FILES)
            yield args.out
        return
    with tempfile.TemporaryDirectory(prefix="diffwmr-tune-") as scratch:
        for name in ("checkpoint.npz", "config.json"):
            if args.resume and (Path(args.out) / name).exists():
                shutil.copy(Path(args.out) / name, scratch)
        yield scratch
