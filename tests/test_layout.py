"""The house rules that a reader relies on: the layering (experiments → cli → tuning →
diffwmr, never the reverse; a deprecated alias names the module above it moved to, and only
imports it when the old name is used), modules small enough to read in one sitting, and
docstrings that cite what is in the repository."""

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAYERS = {
    "diffwmr": 0,
    "tuning": 1,
    "diffwmr_tuning": 1,
    "cli": 2,
    "diffwmr_cli": 2,
    "experiments": 3,
}


def _imports(path):
    """Top-level package names ``path`` imports (relative imports stay in its package)."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0]


def _sources(package):
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", ["diffwmr", "tuning", "cli", "experiments"])
def test_no_module_imports_a_layer_above_its_own(package):
    own = LAYERS[package]
    upward = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in _sources(package)
        for name in _imports(path)
        if LAYERS.get(name, -1) > own
    ]
    assert not upward, upward


def test_the_layering_check_sees_an_upward_import(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from tuning import run\n")  # lazily, inside a function
    assert "tuning" in set(_imports(module))


def _named_modules(path):
    """Module paths (``"pkg.mod"`` or ``"pkg.mod:name"``) written as strings in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            if re.fullmatch(r"[A-Za-z_][\w.]*(:\w+)?", node.value):
                yield node.value.split(".")[0].split(":")[0]


def _is_alias_module(path):
    """A deprecated alias: its ``__getattr__`` is ``diffwmr._deprecated.moved(...)``."""
    return "__getattr__ = moved(" in path.read_text()


@pytest.mark.parametrize("package", ["diffwmr", "tuning"])
def test_only_a_deprecated_alias_names_a_module_above_its_own(package):
    own = LAYERS[package]
    named = [
        f"{path.relative_to(ROOT)} names {name}"
        for path in _sources(package)
        if not _is_alias_module(path)
        for name in _named_modules(path)
        if LAYERS.get(name, -1) > own
    ]
    assert not named, named
    aliases = [p.name for p in _sources(package) if _is_alias_module(p)]
    assert "cli.py" in aliases  # (the check sees the alias tables)


def test_importing_an_old_cli_module_loads_nothing_above_it():
    """The deprecated aliases ``diffwmr.cli`` and ``diffwmr_tuning.cli`` import no package
    above their own until an old name is used."""
    code = """
import sys
def above():
    print(",".join(sorted({m.split(".")[0] for m in sys.modules} & UPPER)) or "-")
UPPER = {"diffwmr_tuning", "diffwmr_cli"}
import diffwmr.cli
above()
import diffwmr_tuning.cli
above()
diffwmr_tuning.cli.main
above()
"""
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT
    )
    # (the last line: an old name used, its new home is loaded)
    assert out.stdout.split() == ["-", "diffwmr_tuning", "diffwmr_cli,diffwmr_tuning"], out.stderr


@pytest.mark.parametrize("package", ["diffwmr", "tuning", "cli"])
def test_modules_are_small_enough_to_read_in_one_sitting(package):
    long = {
        str(p.relative_to(ROOT)): n
        for p in _sources(package)
        if (n := len(p.read_text().splitlines())) > 460
    }
    assert not long, long


# Input checks go through diffwmr.validation: the modules that a rollout, a law, a metric or a
# scenario draw runs through raise no ValueError of their own.
HOT = (
    "simulate.py",
    "integrators.py",
    "models.py",
    "actuators.py",
    "controllers/*.py",
    "running.py",
    "metrics.py",
    "scenarios.py",
    "scenario_fields.py",
    "scenario_actuator.py",
    "plant.py",
)
_RAISE = re.compile(r"\braise\s*\(?\s*ValueError\b")


def _own_value_errors(path):
    """The line numbers of ``path`` that raise a ValueError themselves."""
    lines = path.read_text().splitlines()
    return [i for i, line in enumerate(lines, 1) if _RAISE.search(line)]


def test_hot_modules_leave_their_input_checks_to_validation():
    found = {}
    for pattern in HOT:
        paths = sorted((ROOT / "diffwmr").glob(pattern))
        assert paths, pattern  # the list names modules that exist
        for path in paths:
            if lines := _own_value_errors(path):
                found[str(path.relative_to(ROOT))] = lines
    assert not found, f"check these through diffwmr.validation: {found}"


def test_the_check_scan_sees_a_hand_written_value_error(tmp_path):
    module = tmp_path / "m.py"
    module.write_text(
        "def f(n):\n"
        "    if n < 1:\n"
        '        raise ValueError(f"n must be a positive integer, got {n}")\n'
        "    raise (ValueError if n else TypeError)('no')\n"
        "    check_option_int('n', n)  # the way: no ValueError of its own\n"
    )
    assert _own_value_errors(module) == [3, 4]


def test_code_cites_no_file_outside_the_repository():
    cited = [
        str(p.relative_to(ROOT))
        for package in ("diffwmr", "tuning", "cli", "experiments")
        for p in _sources(package)
        if "DESIGN.md" in p.read_text() or "EQUATIONS.md" in p.read_text()
    ]
    assert not cited, cited


def test_every_public_submodule_is_reachable_from_import_diffwmr():
    import diffwmr

    on_disk = {
        p.stem
        for p in (ROOT / "diffwmr").iterdir()
        if not p.name.startswith("_") and (p.suffix == ".py" or (p / "__init__.py").exists())
    }
    # the command line is no library module; diffwmr.simulate is the function of that name
    assert on_disk - {"cli", "simulate"} <= set(diffwmr.SUBMODULES), on_disk
    assert callable(diffwmr.simulate)
    for name in diffwmr.SUBMODULES:
        assert getattr(diffwmr, name).__name__ == f"diffwmr.{name}"
    assert diffwmr.book.example("3.9").name == "3.9"  # as the README writes it
    with pytest.raises(AttributeError, match="no attribute 'bok'"):
        diffwmr.bok  # noqa: B018
