"""The command-line package: every subcommand is one module of ``diffwmr_cli.commands``,
found on disk. The names that moved — out of diffwmr.cli, tuning.cli, tuning.export_cli, and
the identification out of tuning into diffwmr.identify — still import from their old
modules, with a DeprecationWarning, for one release."""

import importlib
import sys

import diffwmr_cli
import pytest
from diffwmr_cli import app, commands, common
from diffwmr_cli.commands import example, export, identify, montecarlo, tune

from diffwmr import bounded
from diffwmr.identify import bags, demo, fitting, logs, report, residuals

OLD = {
    "diffwmr.cli": {
        "main": app.main,
        "build_parser": app.build_parser,
        "check_out": common.check_out,
        "describe_conditions": common.describe_conditions,
        "describe_comparison": montecarlo.describe_comparison,
        "MONTECARLO_FILES": montecarlo.FILES,
        "run_example": example.run,
        "run_montecarlo": montecarlo.run,
    },
    "diffwmr_tuning.cli": {
        "main": app.main,
        "entry": app.entry,
        "TUNE_FILES": tune.FILES,
        "run_tune": tune.run,
        "run_identify": identify.run,
        "run_export": export.run,
    },
    "diffwmr_tuning.export_cli": {
        "configure": export.configure,
        "main": export.run,
        "read_gains": importlib.import_module("diffwmr_tuning.export").read_gains,
        "ros_params": importlib.import_module("diffwmr_tuning.export").ros_params,
    },
    "diffwmr_tuning.identify_cli": {
        "configure": identify.configure,
        "main": identify.run,
        "POOR_FIT_EXIT": 3,
        "MAX_DELAY": identify.MAX_DELAY,
        "write": report.write,
        "format_table": report.format_table,
        "umbmark": demo.umbmark,
        "demo": demo.demo,
        "DEMO_TRUTH": demo.DEMO_TRUTH,
    },
    "diffwmr_tuning.identify": {
        "fit": fitting.fit,
        "Fit": fitting.Fit,
        "replay": fitting.replay,
        "BOUNDS": fitting.BOUNDS,
        "read_log": logs.read_log,
        "Log": logs.Log,
    },
    "diffwmr_tuning.logs": {"read_log": logs.read_log, "MAX_SAMPLES": logs.MAX_SAMPLES},
    "diffwmr_tuning.bags": {"read_bag": bags.read_bag, "read_logs": bags.read_logs},
    "diffwmr_tuning.residuals": {"ljung_box": residuals.ljung_box, "assess": residuals.assess},
}


@pytest.mark.parametrize(
    "module, name", [(m, n) for m, names in OLD.items() for n in names], ids=str
)
def test_an_old_name_warns_and_is_the_new_object(module, name):
    old = importlib.import_module(module)
    with pytest.warns(DeprecationWarning, match=rf"{module}\.{name} is deprecated: it moved to"):
        value = getattr(old, name)
    assert value is OLD[module][name] or value == OLD[module][name]
    with pytest.warns(DeprecationWarning):
        exec(f"from {module} import {name}", {})
    with pytest.raises(AttributeError, match="has no attribute 'mian'"):
        old.mian  # noqa: B018


ALIAS_MODULES = ("diffwmr.cli", "diffwmr_tuning.cli", "diffwmr_tuning.export_cli")
ALIAS_MODULES += ("diffwmr_tuning.identify_cli",)


@pytest.mark.parametrize(
    "module, name",
    [(m, n) for m in ALIAS_MODULES for n in importlib.import_module(m).MOVED],
    ids=str,
)
def test_every_name_of_an_alias_table_warns_and_resolves(module, name):
    target, _, new = importlib.import_module(module).MOVED[name].partition(":")
    with pytest.warns(DeprecationWarning, match=rf"moved to {target}\.{new or name} "):
        value = getattr(importlib.import_module(module), name)
    assert value is getattr(importlib.import_module(target), new or name)


def test_the_bounded_parameter_transform_has_one_home():
    """diffwmr.identify fits through diffwmr.bounded; the tuner's names are the same objects."""
    from diffwmr_tuning import parametrize

    for name in ("Free", "Field", "Parametrization", "parametrize", "SCALES"):
        assert getattr(parametrize, name) is getattr(bounded, name)
    assert fitting.parametrize is bounded.parametrize


def test_the_subcommands_are_the_modules_of_the_commands_package():
    # (the order diffwmr --help has always listed them in)
    listed = ["example", "montecarlo", "tune", "identify", "export"]
    assert list(app.subcommands())[:5] == listed  # then the newer ones, by name
    assert "falsify" in app.subcommands()
    for module in app.subcommands().values():
        assert isinstance(module.HELP, str) and callable(module.configure)
        assert callable(module.run)
    assert diffwmr_cli.main is app.main


def test_a_new_subcommand_is_one_file(tmp_path, monkeypatch, capsys):
    (tmp_path / "hello.py").write_text(
        'HELP = "say hello"\n'
        "def configure(p):\n    p.add_argument('--name', default='world')\n"
        "def run(args):\n"
        "    if args.name == '': raise ValueError('--name must not be empty')\n"
        "    print(f'hello {args.name}')\n"
    )
    monkeypatch.setattr(commands, "__path__", [*commands.__path__, str(tmp_path)])
    try:
        assert list(app.subcommands())[-1] == "hello"  # (listed after the others)
        assert diffwmr_cli.main(["hello", "--name", "robot"]) == 0
        assert capsys.readouterr().out == "hello robot\n"
        assert diffwmr_cli.main(["hello", "--name", ""]) == 2  # bad input: one line, exit 2
        assert capsys.readouterr().err == "diffwmr hello: error: --name must not be empty\n"
    finally:
        sys.modules.pop("diffwmr_cli.commands.hello", None)
        monkeypatch.undo()
    assert "hello" not in app.subcommands()  # (gone with its file)


def test_a_usage_error_is_one_line_and_exit_2(capsys):
    with pytest.raises(SystemExit) as exit_:
        diffwmr_cli.main(["bogus"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice: 'bogus'" in err
