"""A mutation check of the modules that decide users' answers (issue 44).

Each mutant is one small plausible bug — a sign, an off-by-one, ``<`` for ``<=``, a dropped
wrap — in goals, selection, statistics, metrics, identification, actuators or integrators.
First the listed test files run once unmutated: a test that fails there (a baseline
failure, not the mutant's doing) is deselected from every mutant's run and named in the
table. For each mutant, the script puts it into the working tree, runs the test files it
names (``python -m pytest -n 0 -x -q FILES``, the default suite's marks) and restores the
module in a ``finally`` (its bytes and its modification time). A mutant is *killed* when a
test fails and *survives* when they all pass; a snippet that is not found exactly once is an
*error* (the module changed: update the snippet). The table goes to
``experiments/mutation_results.md``.

    python -m experiments.mutation                 # every mutant (minutes of CPU)
    python -m experiments.mutation --only NAME …   # some of them
    python -m experiments.mutation --list
    python -m experiments.mutation --without tests/test_user_answers.py   # what it adds

Run it from the repository root with the project's environment, alone: it edits the tree
while its tests run. The compiled bytecode of the runs goes to a temporary prefix
(``PYTHONPYCACHEPREFIX``), so no mutant's bytecode outlives it.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.mutants import MUTANTS

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "mutation_results.md"
TIMEOUT_S = 900



def apply(mutant, root=ROOT):
    """``(path, original bytes, stat)`` after writing the mutant; ValueError when its snippet
    does not occur exactly once."""
    path = root / mutant.path
    text = path.read_text()
    count = text.count(mutant.original)
    if count != 1:
        found = "snippet not found" if count == 0 else f"snippet found {count} times"
        raise ValueError(f"{mutant.name}: {found} in {mutant.path}")
    original, stat = path.read_bytes(), path.stat()
    path.write_text(text.replace(mutant.original, mutant.replacement))
    return path, original, stat


def restore(path, original, stat):
    path.write_bytes(original)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns))


def _pytest(arguments, cache, timeout):
    """``(returncode or None on a timeout, seconds, stdout)`` of a default-suite pytest run."""
    env = {**os.environ, "PYTHONPYCACHEPREFIX": cache, "PYTHONDONTWRITEBYTECODE": "1"}
    command = [sys.executable, "-m", "pytest", "-n", "0", "-q", "-p", "no:cacheprovider"]
    start = time.perf_counter()
    try:
        run = [*command, *arguments]
        out = subprocess.run(
            run, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - start, f"timed out after {timeout} s"
    return out.returncode, time.perf_counter() - start, out.stdout or out.stderr[-200:]


def baseline_failures(files, cache, timeout=3 * TIMEOUT_S):
    """The node ids of the tests of ``files`` that fail (or error) with no mutant in."""
    rc, _, out = _pytest(["-rfE", *files], cache, timeout)
    if rc is None:
        raise RuntimeError(f"the baseline run of {files} {out}")
    failed = []
    for line in out.splitlines():
        for mark in ("FAILED ", "ERROR "):
            if line.startswith(mark):
                failed.append(line[len(mark) :].split(" - ")[0].strip())
    return failed


def run_tests(files, cache, deselect=(), timeout=TIMEOUT_S):
    """``(returncode, seconds, last line)`` of the default-suite run of ``files`` (``-x``)."""
    skipped = [a for node in deselect for a in ("--deselect", node)]
    rc, seconds, out = _pytest(["-x", *skipped, *files], cache, timeout)
    lines = [line for line in out.splitlines() if line.strip()]
    return rc, seconds, lines[-1] if lines else ""


def check(mutant, cache, deselect=()):
    """``{name, outcome, seconds, detail}``: killed, survived or error."""
    try:
        path, original, stat = apply(mutant)
    except ValueError as err:
        return {"name": mutant.name, "outcome": "error", "seconds": 0.0, "detail": str(err)}
    if not mutant.tests:
        restore(path, original, stat)
        return {"name": mutant.name, "outcome": "survived", "seconds": 0.0, "detail": "no tests"}
    try:
        rc, seconds, last = run_tests(mutant.tests, cache, deselect)
    finally:
        restore(path, original, stat)
    if rc == 0:
        outcome = "survived"
    elif rc in (1, 2, None):  # a failing test, a collection error (the mutant broke an import)
        outcome = "killed"
    else:
        outcome = "error"
    return {"name": mutant.name, "outcome": outcome, "seconds": seconds, "detail": last}


def _code(names):
    return ", ".join(f"`{name}`" for name in names)


def table(mutants, rows, without=(), deselected=()):
    by_name = {m.name: m for m in mutants}
    counts = {k: sum(r["outcome"] == k for r in rows) for k in ("killed", "survived", "error")}
    lines = [
        "# Mutation check (`python -m experiments.mutation`)",
        "",
        f"{len(rows)} mutants: {counts['killed']} killed, {counts['survived']} survived, "
        f"{counts['error']} errors. Each mutant is put into the tree alone and the test files it "
        "names are run (`python -m pytest -n 0 -x -q FILES`, the default suite's marks)"
        + (f"; left out: {', '.join(without)}." if without else "."),
        "",
        "| mutant | module | what a user would read wrong | tests | outcome | s |",
        "|---|---|---|---|---|---|",
    ]
    if deselected:
        lines[3:3] = ["", f"Failing with no mutant in, so deselected: {_code(deselected)}."]
    for r in rows:
        m = by_name[r["name"]]
        tests = ", ".join(Path(t).name for t in m.tests)
        outcome = r["outcome"] if r["outcome"] != "error" else f"error: {r['detail']}"
        lines.append(
            f"| `{m.name}` | `{m.path}` | {m.why} | {tests} | {outcome} | {r['seconds']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument(
        "--without", nargs="+", default=(), metavar="FILE", help="leave these test files out"
    )
    parser.add_argument("--out", type=Path, default=RESULTS, help="the results table (markdown)")
    args = parser.parse_args(argv)
    if args.list:
        for m in MUTANTS:
            print(f"{m.name:34} {m.path:30} {m.why}")
        return 0
    names = {m.name for m in MUTANTS}
    unknown = sorted(set(args.only or ()) - names)
    if unknown:
        parser.error(f"--only names no mutant {unknown}; --list lists them")
    chosen = [
        m._replace(tests=tuple(t for t in m.tests if t not in args.without))
        for m in MUTANTS
        if not args.only or m.name in args.only
    ]
    # a SIGTERM unwinds through check's finally too, so the module is restored
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    rows = []
    with tempfile.TemporaryDirectory(prefix="mutation-pycache-") as cache:
        files = sorted({t for m in chosen for t in m.tests})
        deselected = baseline_failures(files, cache) if files else []
        for node in deselected:
            print(f"failing with no mutant, deselected: {node}")
        for m in chosen:
            row = check(m, cache, deselected)
            rows.append(row)
            print(f"{m.name:34} {row['outcome']:9} {row['seconds']:6.0f} s  {row['detail']}")
    args.out.write_text(table(chosen, rows, args.without, deselected))
    print(f"wrote {args.out}")
    return 0 if all(r["outcome"] == "killed" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
