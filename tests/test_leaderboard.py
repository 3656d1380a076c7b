"""The leaderboard experiment at its quick size: it runs, records its config, writes every
output, and no tuned law is worse than its book gains on the validation scenarios."""

import copy
import json

import numpy as np
import pytest

from experiments.leaderboard import config
from experiments.leaderboard.run import experiment

OUTPUTS = ("config.json", "leaderboard.json", "leaderboard.md", "robustness.png", "paths.png")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("leaderboard")
    board = experiment(copy.deepcopy(config.QUICK), out, log=lambda text: None)
    return out, board


def test_writes_every_output_and_records_its_config(quick):
    out, board = quick
    for name in OUTPUTS:
        assert (out / name).stat().st_size > 0, name
    for name in ("robustness.png", "paths.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "config.json").read_text()) == json.loads(json.dumps(config.QUICK))
    saved = json.loads((out / "leaderboard.json").read_text())
    assert [r["law"] for r in saved["rows"]] == [r["law"] for r in board["rows"]]
    md = (out / "leaderboard.md").read_text()
    assert all(row["law"] in md for row in board["rows"])
    # batch tuning runs skip tune()'s own figures (tune(..., figures=False))
    assert (out / "tuning").is_dir() and not list((out / "tuning").rglob("*.png"))


def test_one_row_per_law_with_book_and_tuned(quick):
    _, board = quick
    assert [r["example"] for r in board["rows"]] == [law["example"] for law in config.QUICK["laws"]]
    linear = board["rows"][0]
    assert linear["free"] == ["zeta", "g"]
    assert linear["book"]["gains"] == pytest.approx({"zeta": 0.9, "g": 85.0})
    n = config.QUICK["stress"]["n_scenarios"]
    for row in board["rows"]:
        for who in ("book", "tuned"):
            m = row[who]
            assert m["n_scenarios"] == n
            lo, hi = m["success_ci"]
            assert lo <= m["success_rate"] <= hi
            assert set(row[who]["gains"]) == set(row["free"])
        # the paired difference is the difference of the two rates on the same scenarios
        d = row["improvement"]["success_rate"]["mean"]
        assert d == pytest.approx(row["tuned"]["success_rate"] - row["book"]["success_rate"])
        for axis, values in row["sweeps"].items():
            assert values["values"] == config.QUICK["sweeps"][axis]
            for who in ("book", "tuned"):
                rates = np.asarray(values[who]["success_rate"])
                assert rates.shape == (len(values["values"]),)
                assert np.all((0 <= rates) & (rates <= 1))


def test_tuned_no_worse_than_book_on_validation(quick):
    _, board = quick
    for row in board["rows"]:
        book, tuned = row["validation"]["book"], row["validation"]["tuned"]
        assert (tuned["n_diverged"], tuned["cvar"]) <= (book["n_diverged"], book["cvar"])
        if row["selected"] == "book":  # the book's gains kept: the same runs, no difference
            assert row["tuned"]["gains"] == row["book"]["gains"]
            assert row["improvement"]["success_rate"]["mean"] == 0.0


def test_saturation_sweep_changes_the_conditions():
    table = config.sweep_table(config.TRAINING, "saturation_scale", 0.5)
    assert table["actuator"]["u_max"] == [0.5, 7.5]
    assert config.TRAINING["actuator"]["u_max"] == [1.0, 15.0]  # the training table is kept
    assert config.sweep_table(config.TRAINING, "delay", 4)["delay"] == [4, 4]
    with pytest.raises(ValueError, match="stress axis"):
        config.sweep_table(config.TRAINING, "wind", 1.0)


def test_a_laws_own_budget_replaces_the_shared_one():
    """The learned residual trains by gradient alone on more scenarios (its ``tuning``
    entries); every other law keeps the shared budget."""
    from experiments.leaderboard.run import tuning_config

    residual = next(law for law in config.FULL["laws"] if law.get("controller") == "residual")
    own = tuning_config(config.FULL, residual)
    shared = tuning_config(config.FULL, config.FULL["laws"][2])
    assert own["tuner"]["method"] == "adam" and own["scenarios"]["n_train"] == 2000
    assert own["tuner"]["gradient"]["window"] == 100
    assert shared["tuner"]["method"] == "hybrid" and shared["scenarios"]["n_train"] == 400
    assert own["validation"] == shared["validation"]  # the same paired check
