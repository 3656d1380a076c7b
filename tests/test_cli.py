"""The command-line package: every subcommand is one module of ``diffwmr_cli.commands``,
found on disk."""

import sys

import diffwmr_cli
import pytest
from diffwmr_cli import app, commands

from diffwmr import bounded
from diffwmr.identify import fitting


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
