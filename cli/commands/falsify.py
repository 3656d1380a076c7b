"""``diffwmr falsify``: the worst scenarios of the conditions' box for a set of gains
(:mod:`diffwmr.falsify`): worst.json and worst.png; and ``diffwmr montecarlo --replay
worst.json`` (:func:`replay`), which re-simulates them."""

from __future__ import annotations

from pathlib import Path

from ..common import check_out, describe_conditions, remove

HELP = "search the conditions' box for the scenarios where gains come closest to failing"
FILES = ("worst.json", "worst.png")


def configure(p):
    p.add_argument("--gains", metavar="RESULT.json", help="gains from a tuning result.json")
    p.add_argument(
        "--controller",
        metavar="NAME",
        help="the law (default: the --gains result's, else the example's)",
    )
    p.add_argument("--example", metavar="N", help="the book's set-up (default: the result's, else 3.9)")
    p.add_argument(
        "--scenarios",
        metavar="FILE",
        help="TOML file whose [scenarios] and [criteria] give the box and the criterion "
        "(default: the standard conditions)",
    )
    p.add_argument("--budget", type=int, default=10_000, help="rollouts to spend (default 10000)")
    p.add_argument("--restarts", type=int, default=8, help="climbs from the sample's worst (8)")
    p.add_argument(
        "--noise",
        choices=("off", "fixed"),
        default="off",
        help="noise off, or each scenario's drawn from one of 8 fixed seeds (default off)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random sample (0)")
    p.add_argument(
        "--gradient-cost",
        type=int,
        default=3,
        help="rollouts a gradient counts as (its forward and reverse pass; default 3)",
    )
    p.add_argument("--out", default="out/falsify", help="output directory")
    p.add_argument("--force", action="store_true", help="overwrite --out's worst.json")
    p.add_argument("--no-plots", action="store_true", help="skip worst.png")


def study_of(args):
    """``(study config, resolved config, gains)`` of the flags, as ``diffwmr montecarlo``
    builds its study (the same law, set-up, conditions and criteria)."""
    from diffwmr import config as cfg
    from diffwmr import montecarlo as mc
    from diffwmr.files import read_json

    tuned = {args.gains: read_json(args.gains, "tuning result")} if args.gains else {}
    from .montecarlo import _law_to_study

    config = _law_to_study(mc.config.resolve({}), {}, args, tuned)
    if args.scenarios:
        config.update(cfg.scenarios_file(args.scenarios))
    study = mc.study_from_config(config)
    gains = mc.load_gains(args.gains, study) if args.gains else study.setup.gains
    return study, config, gains


def run(args):
    """Search, write worst.json (and worst.png), print the worst scenario found."""
    from diffwmr import falsify as fz
    from diffwmr.files import write_json

    study, config, gains = study_of(args)
    out = Path(args.out)
    check_out(out, FILES, args.force)
    found = fz.falsify(
        study.setup, gains, study.spec, study.criteria, args.budget, args.restarts, args.noise,
        seed=args.seed, gradient_cost=args.gradient_cost,
    )  # fmt: skip
    if args.force:
        remove(out, FILES)
    data = document(study, config, gains, found, args)
    if not args.no_plots:
        plot_worst(study.setup, gains, study.spec, found.records, args.noise, out / "worst.png")
    write_json(out / "worst.json", data)
    print("conditions: " + describe_conditions(study.conditions))
    for line in describe(data):
        print(line)
    print(f"wrote {out}")


def document(study, config, gains, found, args):
    """worst.json: the search's settings, counts and the scenarios found, worst first."""
    delays = found.delays
    return {
        "setup": study.setup.name,
        "controller": study.controller_name,
        "example": config["study"]["example"],
        "gains": {k: _plain(v) for k, v in gains._asdict().items()},
        "config": config,
        "noise": args.noise,
        "noise_note": "off: no noise" if args.noise == "off" else "fixed: seeds 0-7, the "
        "scenarios' sigmas",
        "delay_note": None if delays is None else f"enumerated: every delay {delays[0]}..{delays[-1]} "
        "at each climb's worst point",
        "budget": args.budget,
        "rollouts": found.rollouts,
        "rollout_count": f"a forward run counts 1, a gradient {args.gradient_cost}",
        "sample_size": found.sample_size,
        "sample_worst_margin": found.sample_worst,
        "first_failure_rollouts": found.first_failure,
        "worst_margin": found.records[0]["margin"],
        "scenarios": found.records,
    }


def _plain(value):
    import numpy as np

    value = np.asarray(value)
    return value.item() if value.ndim == 0 else value.tolist()


def describe(data):
    """The printed lines of a worst.json."""
    worst = data["scenarios"][0]
    verdict = "FAILS" if worst["margin"] < 0 else "succeeds"
    return [
        f"noise {data['noise']}; delay {data['delay_note'] or 'fixed'}",
        f"{data['rollouts']} rollouts ({data['rollout_count']}); the random sample's "
        f"worst margin {data['sample_worst_margin']:.4g} of {data['sample_size']}",
        f"worst margin {worst['margin']:.4g} ({verdict}; late error {worst['late_error']:.4g} "
        f"m) at start {_show(worst['start'])}, factors {worst['factors']}, delay "
        f"{worst['delay']}, reference offsets {worst['reference_offsets']}",
    ]


def _show(values):
    return "(" + ", ".join(f"{v:.4g}" for v in values) + ")"


def loaded(path):
    """``(study, gains, worst.json)`` of a worst.json: the set-up, box and criteria rebuilt
    from its config, the gains from its numbers."""
    from diffwmr import montecarlo as mc
    from diffwmr.files import read_json
    from diffwmr.validation import gains_from

    data = read_json(path, "falsify result")
    study = mc.study_from_config(data["config"])
    gains = gains_from(data["gains"], study.setup.gains, where=f"{path}: gains")
    return study, gains, data


def replay(path):
    """``diffwmr montecarlo --replay worst.json``: re-simulate each scenario from its printed
    fields and compare its margin with the recorded one (bit for bit; exit 1 if not)."""
    from diffwmr import falsify as fz

    study, gains, data = loaded(path)
    records = data["scenarios"]
    margins, late = fz.margins_of(
        study.setup, gains, study.spec, study.criteria, records, data["noise"]
    )
    same = 0
    for k, (r, m, e) in enumerate(zip(records, margins, late)):
        exact = float(m) == r["margin"] and float(e) == r["late_error"]
        same += exact
        print(
            f"scenario {k}: margin {float(m):.17g} (recorded {r['margin']:.17g}), late error "
            f"{float(e):.6g} m: {'reproduced bit for bit' if exact else 'DIFFERS'}"
        )
    print(f"{same} of {len(records)} margins reproduced bit for bit")
    return 0 if same == len(records) else 1


def plot_worst(setup, gains, spec, records, noise, path, n=4):
    """worst.png: the ``n`` worst runs' paths against their reference, each labelled with
    its margin."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from diffwmr import falsify as fz
    from diffwmr.scenarios import simulate_scenario

    box = fz.box(spec, setup)
    shown = records[:n]
    batch = fz.fields_of(shown, box)
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    for k, r in enumerate(shown):
        scenario = fz.build(setup, box, jax.tree_util.tree_map(lambda x: x[k], batch), noise)
        rollout = simulate_scenario(setup, gains, scenario)
        reference = scenario.reference or setup.reference
        ref = jax.vmap(reference.sample)(rollout.t)
        line = ax.plot(np.asarray(rollout.q[:, 0]), np.asarray(rollout.q[:, 1]),
                       label=f"#{k}: margin {r['margin']:.3g}, delay {r['delay']}")  # fmt: skip
        ax.plot(np.asarray(ref.x), np.asarray(ref.y), "--", color=line[0].get_color(), lw=0.8)
        ax.plot(*np.asarray(rollout.q[0, :2]), "o", color=line[0].get_color())
    ax.set(xlabel="x (m)", ylabel="y (m)", title="worst scenarios found (dashed: reference)")
    ax.axis("equal")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
