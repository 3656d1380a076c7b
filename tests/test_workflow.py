"""tune → study → compare, as a user runs it: every law's result.json reaches a Monte Carlo
study, the shared [scenarios] table, and the paired comparison of the CLI."""

import contextlib
import io
import json

import diffwmr_cli as cli
import numpy as np
import pytest

from diffwmr import book
from diffwmr import config as cfg
from diffwmr import montecarlo as mc
from diffwmr.files import write_json
from diffwmr.montecarlo.study import criteria_for
from tuning import config as tuning_config
from tuning import problem as tuning_problem

LAW_EXAMPLES = {}
for _num in book.EXAMPLES:
    _setup = book.example(_num)
    if isinstance(_setup, book.Setup):
        LAW_EXAMPLES.setdefault(_setup.controller.name, _num)
TUNABLE = sorted(name for name, num in LAW_EXAMPLES.items() if book.example(num).controller.tunable)


def _config(law, **sections):
    raw = {
        "controller": law,
        "example": LAW_EXAMPLES[law],
        "criteria": {"settle_time": 0.0},
        "scenarios": {"n_train": 2, "n_validation": 2},
        "validation": {"n_scenarios": 4},
        "tuner": {"method": "pso", "pso": {"particles": 2, "generations": 1, "chunk": 1}},
    }
    raw.update(sections)
    return tuning_config.resolve(raw)


def test_every_tunable_law_of_the_book_has_an_example_to_tune_on():
    assert {
        "linear_tracking",
        "mpc_tracking",
        "feedback_linearization",
        "reference_position",
    } <= set(TUNABLE)


@pytest.mark.parametrize("law", TUNABLE)
def test_every_laws_result_gains_are_read_back_by_a_study(law, tmp_path):
    """The fast twin of the round trip below: the gains as result.json writes them (numbers
    and lists) become the law's gains in the study of the same law, for every law."""
    # (the book's car of Example 3.7 steers less than its figure eight's curvature needs)
    allow = {"feasibility": "warn"}
    settings = tuning_problem.prepare(_config(law, setup=allow))
    values = settings.param.free_values(settings.param.template)
    path = tmp_path / "result.json"
    write_json(path, {"controller": law, "gains": values})
    study_config = {
        "study": {"example": LAW_EXAMPLES[law], "controller": law, "n_scenarios": 4},
        "criteria": {"settle_time": 0.0},
        "setup": allow,
    }
    study = mc.study_from_config(study_config)
    gains = mc.load_gains(path, study)
    for name, value in values.items():
        np.testing.assert_allclose(np.asarray(getattr(gains, name)), value, rtol=1e-6)


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        code = cli.main(argv)
    return code, out.getvalue()


@pytest.mark.slow
@pytest.mark.parametrize("law", TUNABLE)
def test_every_law_round_trips_through_tune_and_montecarlo(law, tmp_path):
    tuned = tmp_path / "tuned"
    toml = tmp_path / "tune.toml"
    toml.write_text(_toml(_config(law)))
    argv = ["tune", "--config", str(toml), "--out", str(tuned), "--no-progress"]
    code, printed = _run(argv + ["--allow-infeasible"])  # Example 3.7's car: see above
    assert code == 0, printed
    study = tmp_path / "study.toml"
    study.write_text(
        f'[study]\nexample = "{LAW_EXAMPLES[law]}"\ncontroller = "{law}"\n'
        "n_scenarios = 8\n[criteria]\nsettle_time = 0.0\n"
    )
    code, printed = _run(
        [
            "montecarlo",
            "--config",
            str(study),
            "--gains",
            str(tuned / "result.json"),
            "--compare",
            "--no-plots",
            "--allow-infeasible",
            "--out",
            str(tmp_path / "mc"),
        ]
    )
    assert code == 0 and "paired comparison" in printed, printed


def _toml(config):
    """The TOML of a resolved config (the parts a test changes: flat tables of numbers)."""
    lines = [f'controller = "{config["controller"]}"', f'example = "{config["example"]}"']
    for section, table in (
        ("criteria", {"settle_time": 0.0}),
        ("scenarios", {"n_train": 2, "n_validation": 2}),
        ("validation", {"n_scenarios": 4}),
        ("tuner", {"method": '"pso"'}),
        ("tuner.pso", {"particles": 2, "generations": 1, "chunk": 1}),
    ):
        lines.append(f"[{section}]")
        lines += [f"{k} = {v}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def test_one_scenarios_file_sets_the_conditions_of_both_commands(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(
        "[scenarios]\nq0_box = [0.5, 0.5, 1.0]\ndelay = [0, 2]\n"
        "[scenarios.actuator]\nu_max = [0.8, inf]\n[criteria]\ntolerance = 0.03\n"
    )
    tables = cfg.scenarios_file(path)
    tune = tuning_config.with_scenarios(tuning_config.load_config(preset="quick"), tables)
    settings = tuning_problem.prepare(tune)
    study = mc.study_from_config(mc.PRESETS["quick"], tables)
    # the study adds the actuator's saturation levels to its criteria as it runs, as tune does
    study_criteria = criteria_for(study.criteria, study.spec, study.setup)
    assert settings.spec == study.spec and settings.criteria == study_criteria
    assert study.spec.q0_box == (0.5, 0.5, 1.0) and study.spec.delay == (0, 2)
    assert study.spec.actuator.u_max == (0.8, float("inf")) and study.criteria.tolerance == 0.03
    # untouched keys keep the standard conditions, in both
    assert study.spec.measurement_std == tuple(cfg.STANDARD_SCENARIOS["measurement_std"])
    assert tune["scenarios"]["n_train"] == 200  # the counts stay the config's
    bad = tmp_path / "bad.toml"
    bad.write_text("[study]\nn_scenarios = 3\n")
    with pytest.raises(ValueError, match=r"unknown table \[study\]"):
        cfg.scenarios_file(bad)


def test_the_default_tuning_and_the_default_study_describe_the_same_conditions():
    settings = tuning_problem.prepare(tuning_config.load_config())
    study = mc.study_from_config(mc.PRESETS["default"])
    study_criteria = criteria_for(study.criteria, study.spec, study.setup)
    assert settings.spec == study.spec and settings.criteria == study_criteria
    assert settings.setup.name == study.setup.name


def test_the_api_criteria_default_to_the_standard_ones():
    from diffwmr.metrics import Criteria

    assert Criteria()._asdict() == {**cfg.STANDARD_CRITERIA, "u_max": None}


def test_montecarlo_compares_two_gain_sets_on_the_same_scenarios(tmp_path):
    tuned = tmp_path / "tuned" / "result.json"
    tuned.parent.mkdir()
    write_json(tuned, {"controller": "linear_tracking", "gains": {"zeta": 0.6, "g": 300.0}})
    out = tmp_path / "cmp"
    code, printed = _run(
        [
            "montecarlo",
            "--preset",
            "quick",
            "--n",
            "48",
            "--gains",
            str(tuned),
            "--compare",
            "--out",
            str(out),
        ]
    )
    assert code == 0, printed
    comparison = json.loads((out / "comparison.json").read_text())
    book_summary = json.loads((out / "summary.json").read_text())
    tuned_summary = json.loads((out / "summary_2.json").read_text())
    assert comparison["label_a"] == "book gains"
    assert comparison["label_b"] == f"tuned gains ({tuned})"  # what it is, and its file
    assert comparison["a"]["success_rate"] == book_summary["success_rate"]
    assert comparison["success"]["rate_a"] == book_summary["success_rate"]
    assert comparison["success"]["rate_b"] == tuned_summary["success_rate"]
    assert tuned_summary["gains"] == {"zeta": 0.6, "g": 300.0}
    # these gains are worse than the book's (g = 300 saturates and chatters under noise)
    assert tuned_summary["success_rate"] < book_summary["success_rate"]
    assert (
        "paired comparison (48 scenarios)" in printed
        and "warning: lower success rate with tuned" in printed
    )
    for name in ("fan.png", "metrics.png", "metrics.npz", "metrics_2.npz"):
        assert (out / name).stat().st_size > 0
    # a second run into the same directory is refused unless forced
    code, _ = _run(["montecarlo", "--preset", "quick", "--n", "8", "--out", str(out)])
    assert code == 2


def test_the_example_command_runs_the_planning_example_too(tmp_path):
    code, printed = _run(["example", "3.17", "--out", str(tmp_path)])
    assert code == 0 and "total time 6.92" in printed, printed
    assert (tmp_path / "example_3.17.png").stat().st_size > 0
