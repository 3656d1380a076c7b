"""The robustness margin (diffwmr.running.margin, its soft-min), the falsification search
(diffwmr.falsify), ``diffwmr falsify`` and ``diffwmr montecarlo --replay``: checked against
central differences, a NumPy recomputation, the box, and a random sample of the same size."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffwmr import book
from diffwmr import config as cfg
from diffwmr import falsify as fz
from diffwmr.metrics import Criteria, RunningMetrics, criteria_scales, scenario_metrics
from diffwmr.running import Running
from diffwmr.scenarios import replay, sample, simulate_scenario

STEPS = 240  # 7.9 s of Example 3.9: the settle time 5 s and three seconds judged
CRITERIA = Criteria(tolerance=0.02, settle_time=5.0, heading_tolerance=0.5, bound=2.0)


@pytest.fixture(scope="module")
def setup():
    return book.example("3.9")._replace(steps=STEPS)


@pytest.fixture(scope="module")
def spec(setup):
    return cfg.scenario_spec(cfg.STANDARD_SCENARIOS, setup)


@pytest.fixture(scope="module")
def batch(setup, spec):
    # harsher than the standard box (a longer delay range, a tighter tolerance): both outcomes
    return sample(spec._replace(delay=(0, 12)), setup, seed=3, n=64)


def _soft(setup, gains, q0, temperature, criteria=CRITERIA):
    scales = criteria_scales(criteria) + (temperature,)
    acc = Running(None, ("soft_margin",), criteria.settle_time, scales)
    return setup.run(gains=gains, q0=q0, accumulate=acc).value.soft_margin


def test_the_soft_margin_gradient_matches_central_differences(setup):
    """d(soft margin)/d(start) and d/d(gains) in float64 against central differences."""
    q0 = jnp.asarray(setup.q0) + jnp.array([0.1, -0.05, 0.4])
    grad_q0 = jax.grad(lambda q: _soft(setup, setup.gains, q, 0.05))(q0)
    h = 1e-6
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        up, down = (_soft(setup, setup.gains, q0 + sign * e, 0.05) for sign in (1, -1))
        fd = (up - down) / (2 * h)
        assert abs(float(grad_q0[i]) - float(fd)) <= 1e-6 + 1e-5 * abs(float(fd)), (i, grad_q0, fd)
    assert np.any(np.abs(np.asarray(grad_q0)) > 1e-3)  # not a flat function


def test_the_soft_margin_tends_to_the_exact_one_from_below(setup):
    q0 = jnp.asarray(setup.q0) + jnp.array([0.2, 0.1, -1.0])
    rollout = setup.run(q0=q0)
    exact = float(scenario_metrics(rollout, setup.reference, CRITERIA).margin)
    n_terms = 3 * (STEPS + 1)
    gaps = []
    for temperature in (0.1, 0.01, 0.001):
        soft = float(_soft(setup, setup.gains, q0, temperature))
        assert exact - temperature * np.log(n_terms) - 1e-12 <= soft <= exact + 1e-12
        gaps.append(exact - soft)
    assert gaps[2] < gaps[1] < gaps[0]


def _numpy_margin(rollout, reference, c):
    t, q = np.asarray(rollout.t), np.asarray(rollout.q)
    ref = jax.vmap(reference.sample)(rollout.t)
    e = np.hypot(np.asarray(ref.x) - q[:, 0], np.asarray(ref.y) - q[:, 1])
    h = np.abs((np.asarray(ref.phi) - q[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    late = t >= c.settle_time - 1e-9 * (t[1] - t[0])
    if not (np.isfinite(q).all() and np.isfinite(np.asarray(rollout.u)).all()):
        return -np.inf
    terms = [
        (c.tolerance - e[late]) / c.tolerance,
        (c.heading_tolerance - h[late]) / c.heading_tolerance,
    ]
    return min(min(x.min() for x in terms), ((c.bound + e[0] - e) / c.bound).min())


def test_the_exact_margin_is_a_numpy_recomputation_and_its_sign_is_success(setup, batch):
    rollouts, _ = replay(setup, setup.gains, batch)
    assert batch.reference is None  # (the standard box moves no reference)
    stored = jax.vmap(lambda r: scenario_metrics(r, setup.reference, CRITERIA))(rollouts)
    accumulate = RunningMetrics(CRITERIA)
    run = lambda s: simulate_scenario(setup, setup.gains, s, accumulate=accumulate).value
    running = jax.vmap(run)(batch)
    for k in range(batch.q0.shape[0]):
        one = jax.tree_util.tree_map(lambda x: x[k], rollouts)
        expected = _numpy_margin(one, setup.reference, CRITERIA)
        assert float(stored.margin[k]) == pytest.approx(expected, abs=1e-9)
        assert float(running.margin[k]) == pytest.approx(expected, abs=1e-9)
    success = np.asarray(running.success)
    assert 0 < success.sum() < success.size  # both outcomes are judged
    assert np.array_equal(np.asarray(running.margin) >= 0, success)
    assert np.array_equal(np.asarray(stored.margin) >= 0, np.asarray(stored.success))


@pytest.fixture(scope="module")
def found(setup, spec):
    return fz.falsify(setup, setup.gains, spec, CRITERIA, budget=240, restarts=4, seed=1)


def test_the_search_keeps_to_its_budget_and_to_the_box(setup, spec, found):
    assert found.rollouts <= 240
    box = fz.box(spec, setup)
    for r in found.records:
        assert np.all(np.abs(r["start_offset"]) <= box.start + 1e-12)
        for p, h in box.mismatch.items():
            assert 1 - h - 1e-12 <= r["factors"][p] <= 1 + h + 1e-12
        assert box.delay[0] <= r["delay"] <= box.delay[1]
        assert r["success"] == (r["margin"] >= 0)
    margins = [r["margin"] for r in found.records]
    assert margins == sorted(margins)


def test_the_worst_found_is_at_or_below_a_random_sample_of_the_same_size(setup, spec, found):
    from diffwmr.montecarlo import Study

    noise_free = spec._replace(measurement_std=None, slip_std=None)
    study = Study(setup, noise_free, found.rollouts, 7, CRITERIA, 256, None)(setup.gains)
    sampled = float(np.min(study.metrics["margin"]))
    assert found.records[0]["margin"] <= sampled
    assert found.records[0]["margin"] <= found.sample_worst


def test_each_record_rebuilt_and_simulated_apart_gives_its_margin(setup, spec, found):
    box = fz.box(spec, setup)
    batch = fz.fields_of(found.records, box)
    for k, r in enumerate(found.records):
        scenario = fz.build(setup, box, jax.tree_util.tree_map(lambda x: x[k], batch))
        rollout = simulate_scenario(setup, setup.gains, scenario)
        reference = scenario.reference or setup.reference
        assert float(scenario_metrics(rollout, reference, CRITERIA).margin) == pytest.approx(
            r["margin"], abs=1e-9
        )
        assert _numpy_margin(rollout, reference, CRITERIA) == pytest.approx(r["margin"], abs=1e-9)


def test_falsify_writes_worst_json_and_replay_reproduces_it_bit_for_bit(tmp_path, capsys):
    from diffwmr_cli.app import main

    out = tmp_path / "run"
    assert main(["falsify", "--budget", "150", "--restarts", "2", "--out", str(out)]) == 0
    data = json.loads((out / "worst.json").read_text())
    assert data["noise"] == "off" and data["rollouts"] <= 150 and "enumerated" in data["delay_note"]
    assert (out / "worst.png").stat().st_size > 0
    assert main(["montecarlo", "--replay", str(out / "worst.json")]) == 0
    n = len(data["scenarios"])
    assert f"{n} of {n} margins reproduced bit for bit" in capsys.readouterr().out
    data["scenarios"][0]["margin"] += 1e-15  # a changed margin is caught
    (out / "worst.json").write_text(json.dumps(data))
    assert main(["montecarlo", "--replay", str(out / "worst.json")]) == 1


def test_a_gaussian_start_has_no_box(setup, spec):
    with pytest.raises(ValueError, match="falsify needs a bounded start"):
        fz.box(spec._replace(q0_std=(0.1, 0.1, 0.1)), setup)


@pytest.fixture(scope="module")
def robust(setup, spec):
    from diffwmr_tuning.falsify import robust_tune

    def run(goal, **options):
        settings = dict(rounds=3, steps=8, training=8, budget=200, restarts=4, seed=2) | options
        return robust_tune(setup, spec, CRITERIA, worst_margin=goal, **settings)

    return run


def _worst_found(setup, spec, gains):
    found = fz.falsify(setup, gains, spec, CRITERIA, budget=200, restarts=4, seed=2)
    return found.records[0]["margin"]


# the book's worst margin found is −0.54; the first tuned candidate's −0.29
@pytest.mark.parametrize("goal, selected", [(-1.0, "book"), (-0.3, "tuned"), (0.9, "none")])
def test_tuning_with_worst_margin_never_returns_gains_whose_worst_case_is_below_it(
    setup, spec, robust, goal, selected
):
    result = robust(goal)
    assert result.selected == selected
    assert result.book["worst_margin"] == _worst_found(setup, spec, setup.gains)
    if result.gains is None:  # none met it: the last candidate's worst case is below it
        assert not result.met and result.tuned["worst_margin"] < goal
        assert result.book["worst_margin"] < goal
    else:
        assert result.met and _worst_found(setup, spec, result.gains) >= goal


@pytest.mark.parametrize("offset", [2.5, 6.0])
def test_a_far_start_is_judged_from_its_own_error(setup, offset):
    """The divergence bound counts from the start's error: the margin's bound term too."""
    q0 = jnp.asarray(setup.q0) + jnp.array([offset, 0.0, 0.0])
    rollout = setup.run(q0=q0)
    stored = scenario_metrics(rollout, setup.reference, CRITERIA)
    running = setup.run(q0=q0, accumulate=RunningMetrics(CRITERIA)).value
    expected = _numpy_margin(rollout, setup.reference, CRITERIA)
    assert float(stored.margin) == pytest.approx(expected, abs=1e-9)
    assert float(running.margin) == pytest.approx(expected, abs=1e-9)
    assert bool(running.success) == (float(running.margin) >= 0)
    assert bool(stored.success) == (float(stored.margin) >= 0)
    assert float(_soft(setup, setup.gains, q0, 0.001)) <= float(running.margin) + 1e-12


def test_restarts_that_climbed_into_one_basin_are_listed_once():
    """Points of the box within falsify.SAME_POINT of each other (unit coordinates), of one
    delay and seed, are one scenario; a delay or a coordinate apart, two (the figure of the
    small box listed one basin four times)."""
    from diffwmr import falsify as fz

    u = np.array([0.2, 0.7, 1.0])
    assert fz._same_point(u, u + 0.5 * fz.SAME_POINT, 6, 6, None, None)
    assert not fz._same_point(u, u + 0.5 * fz.SAME_POINT, 6, 5, None, None)
    assert not fz._same_point(u, u + [0.0, 2 * fz.SAME_POINT, 0.0], 6, 6, None, None)
    assert not fz._same_point(u, u, 6, 6, 0, 1)
