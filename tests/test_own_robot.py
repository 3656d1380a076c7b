"""A new user's path with a robot of their own (issue 30): three logs of a continuous-lag
robot written independently of diffwmr (experiments/identify/robot.py) → ``diffwmr identify``
→ ``diffwmr tune --model`` → ``diffwmr montecarlo --model --compare``: one set of conditions,
printed by both commands, and tuned gains no worse than the book's on the study. The fast
twin of the conditions is tests/test_goals.py's ``test_tune_and_montecarlo_share_...``."""

import contextlib
import io
import json

import numpy as np
import pytest
from diffwmr_cli import main

from experiments.identify import robot
from tests import tiny_tuning


def _cli(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _write_logs(folder):
    paths = []
    for i in range(3):
        t, u = robot.commands(400, i)  # 20 s at 50 ms
        q = robot.simulate(t, u, robot.ISSUE_ROBOT, robot.ISSUE_NOMINAL)
        q = robot.noisy(q, (1e-3, 1e-3, 2e-3), 10 + i)
        path = folder / f"run{i}.csv"
        rows = np.column_stack([t, q, u])
        np.savetxt(path, rows, delimiter=",", header="t,x,y,phi,v,omega", comments="")
        paths.append(path)
    return paths


@pytest.mark.slow
def test_identify_tune_study_of_a_hidden_robot_is_no_worse_than_the_book(tmp_path):
    logs = _write_logs(tmp_path)
    argv = ["identify", *[a for p in logs for a in ("--log", str(p))], "--nominal", "L=0.3,r=0.05"]
    code, printed, err = _cli([*argv, "--out", str(tmp_path / "id")])
    assert code == 0, err
    model = json.loads((tmp_path / "id" / "model.json").read_text())
    for name in ("r_right", "r_left", "L", "tau"):  # the truth within 3 σ, or a warning
        off = abs(model["params"][name] - robot.ISSUE_ROBOT[name]) / model["std"][name]
        assert off < 3 or model["warnings"], (name, off)
    # the delay is continuous now: one 50 ms sample, to a millisecond
    assert abs(model["delay_s"] - robot.ISSUE_ROBOT["delay"] * 0.05) < 1e-3, model["delay_s"]

    (tmp_path / "tiny.toml").write_text(tiny_tuning.TOML)
    model_path = str(tmp_path / "id" / "model.json")
    code, tuned_out, err = _cli(
        [
            "tune",
            "--config",
            str(tmp_path / "tiny.toml"),
            "--model",
            model_path,
            "--out",
            str(tmp_path / "tuned"),
            "--no-progress",
        ]
    )
    assert code == 0, err
    result = json.loads((tmp_path / "tuned" / "result.json").read_text())
    # the identified delay (one 50 ms sample, continuous), in seconds under the exact
    # integrator (tune's default)
    assert result["conditions"]["delay_time"] == pytest.approx([model["delay_s"]] * 2)
    assert result["conditions"]["delay_time"][0] == pytest.approx(0.05, abs=1e-3)
    study_n = str(tiny_tuning.CONFIG["validation"]["n_scenarios"])
    code, study_out, err = _cli(
        [
            "montecarlo",
            "--preset",
            "quick",
            "--n",
            study_n,
            "--model",
            model_path,
            "--gains",
            str(tmp_path / "tuned" / "result.json"),
            "--compare",
            "--out",
            str(tmp_path / "study"),
            "--no-plots",
            "--no-progress",
        ]
    )
    assert code == 0, err
    line = lambda text: next(x for x in text.splitlines() if x.startswith("conditions: "))
    assert line(tuned_out) == line(study_out)  # one set of conditions, printed by both
    comparison = json.loads((tmp_path / "study" / "comparison.json").read_text())
    # never significantly worse than the book's gains on the study of the same conditions
    assert comparison["success"]["ci"][1] >= 0, comparison["success"]
    assert comparison["b"]["n_diverged"] <= comparison["a"]["n_diverged"]
