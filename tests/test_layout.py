"""The house rules that a reader relies on: the layering (experiments → cli → tuning →
diffwmr, never the reverse), an import graph without a circle and without forwarding
modules, modules small enough to read in one sitting, and docstrings that cite what is in
the repository."""

import ast
import re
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


@pytest.mark.parametrize("package", ["diffwmr", "tuning"])
def test_no_module_names_a_module_above_its_own(package):
    """Not even as a string (an import by name, a table of where names went)."""
    own = LAYERS[package]
    named = [
        f"{path.relative_to(ROOT)} names {name}"
        for path in _sources(package)
        for name in _named_modules(path)
        if LAYERS.get(name, -1) > own
    ]
    assert not named, named


# --- the import graph: no circle, no forwarding module -------------------------------------

INSTALLED = {"diffwmr": "diffwmr", "tuning": "diffwmr_tuning", "cli": "diffwmr_cli"}
"""Each folder and the name it installs as (``tuning.X`` and ``cli.X`` are those too)."""


def _module_files(root=ROOT):
    """``{dotted module name: path}`` of every module of ``diffwmr``, ``tuning``, ``cli``."""
    out = {}
    for folder, name in INSTALLED.items():
        for path in sorted((root / folder).rglob("*.py")):
            parts = list(path.relative_to(root / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join([name, *parts])] = path
    return out


def _canonical(name):
    head, _, rest = name.partition(".")
    head = {"tuning": "diffwmr_tuning", "cli": "diffwmr_cli"}.get(head, head)
    return f"{head}.{rest}" if rest else head


def import_graph(root=ROOT):
    """``{module: {modules it imports}}`` over the three packages: every import statement,
    at module level or inside a function, relative ones resolved; ``from p import m`` is an
    edge to the module ``p.m`` when there is one, else to ``p``."""
    files = _module_files(root)
    graph = {}
    for module, path in files.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets.update(_canonical(alias.name) for alias in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = _canonical(node.module) if node.level == 0 else package
                if node.level:
                    for _ in range(node.level - 1):
                        base = base.rpartition(".")[0]
                    base = f"{base}.{node.module}" if node.module else base
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    targets.add(sub if sub in files else base)
        graph[module] = {t for t in targets if t in files and t != module}
    return graph


def circles(graph):
    """The strongly connected components of more than one module (Tarjan), sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while (w := stack.pop()) != v:
                on_stack.discard(w)
                component.append(w)
            on_stack.discard(v)
            if component:
                found.append(sorted([v, *component]))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_the_import_graph_has_no_circle():
    assert circles(import_graph()) == []


def test_the_circle_check_sees_a_lazy_import_back(tmp_path):
    for folder, text in {
        "diffwmr/__init__.py": "",
        "diffwmr/laws.py": "def make():\n    from diffwmr import setups\n",
        "diffwmr/setups.py": "from .laws import make\n",
        "diffwmr/io/__init__.py": "",
        "diffwmr/io/a.py": "from . import b\n",
        "diffwmr/io/b.py": "import diffwmr.io.c\n",
        "diffwmr/io/c.py": "def f():\n    from ..io import a\n",
        "tuning/__init__.py": "from tuning import run\n",
        "tuning/run.py": "import diffwmr_tuning\n",
        "cli/__init__.py": "",
    }.items():
        (tmp_path / folder).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / folder).write_text(text)
    assert circles(import_graph(tmp_path)) == [
        ["diffwmr.io.a", "diffwmr.io.b", "diffwmr.io.c"],
        ["diffwmr.laws", "diffwmr.setups"],
        ["diffwmr_tuning", "diffwmr_tuning.run"],
    ]


def _forwards_only(path):
    """A module that only forwards: a module ``__getattr__``, or nothing but its docstring and
    imports (a package's ``__init__`` gathers its modules' names and is not one)."""
    body = ast.parse(path.read_text(), str(path)).body
    names = [getattr(t, "id", "") for n in body if isinstance(n, ast.Assign) for t in n.targets]
    names += [n.name for n in body if isinstance(n, ast.FunctionDef)]
    if "__getattr__" in names:
        return True
    kept = [n for n in body if not isinstance(n, (ast.Import, ast.ImportFrom, ast.Expr))]
    return path.name != "__init__.py" and not kept


def test_tuning_holds_no_forwarding_module(tmp_path):
    forwarding = [p.name for p in _sources("tuning") if _forwards_only(p)]
    assert not forwarding, forwarding
    alias = tmp_path / "logs.py"
    alias.write_text('"""Moved."""\nfrom diffwmr.identify.logs import *  # noqa: F403\n')
    lazy = tmp_path / "bags.py"
    lazy.write_text("from x import moved\n__getattr__ = moved(__name__, {})\n")
    assert _forwards_only(alias) and _forwards_only(lazy)
    assert not _forwards_only(ROOT / "tuning" / "goals.py")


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
    # diffwmr.simulate is the function of that name
    assert on_disk - {"simulate"} <= set(diffwmr.SUBMODULES), on_disk
    assert callable(diffwmr.simulate)
    for name in diffwmr.SUBMODULES:
        assert getattr(diffwmr, name).__name__ == f"diffwmr.{name}"
    assert diffwmr.book.example("3.9").name == "3.9"  # as the README writes it
    with pytest.raises(AttributeError, match="no attribute 'bok'"):
        diffwmr.bok  # noqa: B018
