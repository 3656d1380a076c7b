"""Every Python snippet of README.md runs as written: sizes are reduced only through the
environment variable ``DIFFWMR_EXAMPLE_SIZE`` that the snippets read."""

import re
from pathlib import Path

import pytest

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, re.S)


def test_the_readme_has_python_snippets():
    assert len(BLOCKS) >= 4


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_snippet_runs_as_written(index, tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFWMR_EXAMPLE_SIZE", "8")
    monkeypatch.chdir(tmp_path)
    code = compile(BLOCKS[index], f"README.md python block {index + 1}", "exec")
    exec(code, {"__name__": f"readme_{index}"})  # noqa: S102 - the README's own code


def test_the_readme_is_a_reference_not_a_history():
    """≤ 400 lines (room for new sections in a reference, the long tables in docs/), and no
    figure tied to a commit name: a figure names the command that prints it."""
    assert len(README.splitlines()) <= 400
    assert not re.search(r"commit `[0-9a-f]{7}", README)
    quick_start = re.search(r"## Quick start\n\n```bash\n(.*?)```", README, re.S).group(1)
    assert len(quick_start.strip().splitlines()) == 2
