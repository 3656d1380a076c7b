"""Fuzzed configs (issue 9): whatever a TOML config holds — unknown keys, wrong types,
out-of-range or non-finite values, nested tables, bytes that are not TOML — the tune and
Monte Carlo loaders either accept it or raise a one-line ValueError/TypeError before anything
is traced, and the CLI turns that into one line on stderr and exit code 2. Nothing here
simulates: the CLI runs stop right after loading (``_Loaded``)."""

import contextlib
import io
import json
import math
import tempfile
from pathlib import Path

import diffwmr_cli as cli
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from diffwmr import book
from diffwmr import montecarlo as mc
from diffwmr.controllers import REGISTRY
from tuning import config as tuning_config
from tuning import run

FUZZ = settings(
    max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None
)


class _Loaded(BaseException):
    """Raised instead of running: the config got through every check (not an Exception, so
    the CLI's error handler cannot swallow it)."""


# --- a TOML writer (tomllib only reads) --------------------------------------------------------


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        )
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"


def toml_dumps(config):
    """TOML text of a dict: top-level keys as ``key = value`` with inline tables."""
    return "".join(f"{json.dumps(k)} = {_toml_value(v)}\n" for k, v in config.items())


# --- strategies ----------------------------------------------------------------------------------

NAMES = sorted(REGISTRY) + sorted(book.EXAMPLES) + list(tuning_config.METHODS)
NAMES += ["mean", "cvar", "log"]
NUMBERS = st.one_of(
    st.integers(-(2**63), 2**63 - 1),
    st.integers(-3, 40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-2.0, 20.0),
)
SCALARS = st.one_of(NUMBERS, st.booleans(), st.text(max_size=6), st.sampled_from(NAMES))
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.lists(NUMBERS, min_size=2, max_size=3),
        st.dictionaries(
            st.text(max_size=5) | st.sampled_from(["lo", "hi", "scale", "L"]), inner, max_size=3
        ),
    ),
    max_leaves=6,
)


def _paths(schema, prefix=()):
    """Every key path of a schema (nested dicts of leaves)."""
    out = []
    for key, spec in schema.items():
        path = (*prefix, key)
        out += _paths(spec, path) if isinstance(spec, dict) else [path]
    return out


TUNE_PATHS = _paths(run.SCHEMA) + [
    ("gains", "zeta", "lo"),
    ("gains", "g", "hi"),
    ("gains", "zeta", "scale"),
    ("gains", "K"),
    ("controller_options", "schedule"),
    ("controller_options", "dt"),
    ("scenarios", "actuator", "u_max"),
    ("scenarios", "actuator", "tau"),
    ("scenarios", "mismatch", "L"),
    ("scenarios", "reference", "ax"),
]
MC_PATHS = [(s, k) for s, keys in mc.SCHEMA.items() for k in keys] + [
    ("study", "controller_options", "schedule"),
    ("scenarios", "mismatch", "r"),
    ("scenarios", "reference", "period"),
]


def _set(config, path, value):
    for key in path[:-1]:
        if not isinstance(config.get(key), dict):
            config[key] = {}
        config = config[key]
    config[path[-1]] = value


PLAUSIBLE = st.one_of(
    st.integers(0, 4),
    st.floats(0.0, 3.0),
    st.lists(st.floats(0.0, 1.0), min_size=2, max_size=3),
    st.lists(st.integers(0, 3), min_size=2, max_size=2),
    st.sampled_from(NAMES),
)


@st.composite
def mutated(draw, base, paths):
    """``base`` with a key or two (known paths, or unknown ones at random depth) set to random
    or plausible values: near-valid configs that get past the first checks to the deeper ones."""
    config = json.loads(json.dumps(base))
    for _ in range(draw(st.integers(1, 2))):
        path = draw(st.sampled_from(paths))
        if draw(st.integers(0, 5)) == 0:  # an unknown key somewhere
            path = (*path[: draw(st.integers(0, len(path) - 1))], draw(st.text(max_size=6)))
        _set(config, path, draw(PLAUSIBLE if draw(st.booleans()) else VALUES))
    return config


TUNE_BASE = {"scenarios": {"n_train": 2, "n_validation": 2}}
MC_BASE = {"study": {"example": "3.9", "n_scenarios": 2}}


def _clean(err):
    """A clean error: ValueError/TypeError with a one-line, non-empty message."""
    assert isinstance(err, (ValueError, TypeError)), repr(err)
    text = str(err)
    assert text and "\n" not in text, repr(text)


def _load_tune(raw):
    config = run.resolve(raw)
    run.prepare(config)
    return config


# --- loaders, on dicts (as tomllib returns them) ------------------------------------------------


@FUZZ
@given(mutated(TUNE_BASE, TUNE_PATHS))
def test_tune_loader_accepts_or_refuses_cleanly(raw):
    try:
        _load_tune(raw)
    except Exception as err:  # noqa: BLE001 - the type is what is tested
        _clean(err)


@FUZZ
@given(st.dictionaries(st.text(max_size=8) | st.sampled_from(list(run.SCHEMA)), VALUES, max_size=4))
def test_tune_loader_on_arbitrary_tables(raw):
    try:
        _load_tune(raw)
    except Exception as err:  # noqa: BLE001
        _clean(err)


@FUZZ
@given(mutated(MC_BASE, MC_PATHS))
def test_montecarlo_loader_accepts_or_refuses_cleanly(raw):
    try:
        mc.study_from_config(raw)
    except Exception as err:  # noqa: BLE001
        _clean(err)


@FUZZ
@given(st.dictionaries(st.text(max_size=8) | st.sampled_from(list(mc.SCHEMA)), VALUES, max_size=3))
def test_montecarlo_loader_on_arbitrary_tables(raw):
    try:
        mc.study_from_config(raw)
    except Exception as err:  # noqa: BLE001
        _clean(err)


# --- the CLI on TOML files -----------------------------------------------------------------------


def _stop_tune(config, out, **kw):
    run.prepare(config)
    raise _Loaded


def _stop_montecarlo(*args, **kw):
    raise _Loaded


def _cli(argv):
    """``(exit code or "loaded", stderr)`` of an in-process CLI call that stops after loading."""
    err = io.StringIO()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(run, "tune", _stop_tune)
        mp.setattr(mc.Study, "__call__", _stop_montecarlo)
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = cli.main(argv)
            except _Loaded:
                code = "loaded"
    return code, err.getvalue()


def _assert_cli_outcome(command, code, err):
    if code == "loaded":
        return
    assert code == 2, (code, err)
    assert err.count("\n") == 1 and err.startswith(f"diffwmr {command}: error: "), err


@settings(max_examples=60, deadline=None, database=None)
@given(
    st.sampled_from(["tune", "montecarlo"]),
    st.data(),
)
def test_cli_on_fuzzed_toml_gives_one_line_and_exit_2(command, data):
    base, paths = (TUNE_BASE, TUNE_PATHS) if command == "tune" else (MC_BASE, MC_PATHS)
    raw = data.draw(mutated(base, paths))
    text = toml_dumps(raw)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.toml"
        path.write_text(text)
        code, err = _cli([command, "--config", str(path), "--out", str(Path(tmp) / "o")])
    _assert_cli_outcome(command, code, err)


@settings(max_examples=40, deadline=None, database=None)
@given(st.sampled_from(["tune", "montecarlo"]), st.binary(max_size=40) | st.text(max_size=40))
def test_cli_on_bytes_that_are_not_toml(command, content):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.toml"
        if isinstance(content, str):
            path.write_text(content)
        else:
            path.write_bytes(content)
        code, err = _cli([command, "--config", str(path), "--out", str(Path(tmp) / "o")])
    _assert_cli_outcome(command, code, err)


def test_the_toml_writer_round_trips():
    import tomllib

    raw = {"a": 1, "b": [1.5, math.inf], "t": {"x y": "s", "n": {"k": False}}}
    assert tomllib.loads(toml_dumps(raw)) == raw
    assert math.isnan(tomllib.loads(toml_dumps({"v": math.nan}))["v"])


# --- named bad input: each refused in one line that names the key and what is allowed -----------


@pytest.mark.parametrize(
    "command, toml, message",
    [
        ("tune", "seed = 18446744073709551615", r"seed must be an integer in \[0, 4294967295\]"),
        ("tune", "seed = -1", r"seed must be an integer in \[0, 4294967295\]"),
        (
            "tune",
            "[tuner.pso]\nparticles = 1",
            r"tuner.pso.particles must be an integer in \[2, 4096\]",
        ),
        ("tune", "[tuner.pso]\ninertia = nan", r"tuner.pso.inertia must be a number \(finite\)"),
        (
            "tune",
            "[tuner.gradient]\nchunk = 0",
            r"tuner.gradient.chunk must be an integer in \[1, ",
        ),
        (
            "tune",
            "[tuner]\ncheckpoint_every = -1",
            r"tuner.checkpoint_every must be an integer in \[0, ",
        ),
        (
            "tune",
            "[scenarios]\nn_validation = 0",
            r"scenarios.n_validation must be an integer in \[1, ",
        ),
        ("tune", "[scenarios]\nactuator = {u_max = 3}", r"scenarios.actuator.u_max must be 2"),
        (
            "tune",
            "[scenarios]\nactuator = {foo = [1, 2]}",
            r"unknown config key scenarios.actuator.foo; allowed keys in "
            r"\[scenarios.actuator\]: u_max, rate_max, tau",
        ),
        ("tune", 'example = "3.17"', r"example: example 3.17 has no controller.*'3.9'"),
        (
            "tune",
            'controller = "orientation"\nexample = "3.9"\n[controller_options]\nk = 1',
            "unknown config key controller_options.k; orientation accepts: drive",
        ),
        ("tune", "[scenarios]\nreference = {ax = nan}", r"reference\['ax'\] must be a finite"),
        (
            "tune",
            "[objective]\nlimit = 1.0\nu_max = [nan, 1]",
            "objective.u_max must be 2 finite numbers > 0",
        ),
        (
            "montecarlo",
            "[scenarios]\ndelay = [0, 1000000000000]",
            "delay must be at most the 910 steps of the run",
        ),
        (
            "tune",
            'controller = "feedback_linearization"\nexample = "3.8"\n'
            "controller_options = {dt = 0.01}",
            "controller_options.dt must be the sampling time 0.033 s of example 3.8, got 0.01",
        ),
        ("montecarlo", "[study]\ncontroller = 'nope'", "controller must be one of.*linear_track"),
        (
            "montecarlo",
            "[study]\ncontroller = 'linear_tracking'\ncontroller_options = {foo = 1}",
            "unknown config key study.controller_options.foo; linear_tracking accepts: schedule",
        ),
        ("montecarlo", "[study]\nexample = '3.17'", "study.example: example 3.17 has no contr"),
        ("montecarlo", "[study]\nseed = 4294967296", r"study.seed must be an integer in \[0"),
        (
            "montecarlo",
            "[criteria]\ntolerance = -1.0",
            "criteria.tolerance must be a finite number > 0",
        ),
        ("montecarlo", "[criteria]\nbound = inf", r"criteria.bound must be a number \(finite\)"),
        ("montecarlo", "[actuator]\nu_max = [-1, 2]", "actuator.u_max must be 2 numbers > 0"),
        ("montecarlo", "[actuator]\ntau = [nan, 0]", "actuator.tau must be 2 finite numbers >= 0"),
    ],
)
def test_named_bad_configs_are_one_clear_line(tmp_path, command, toml, message):
    import re

    path = tmp_path / "c.toml"
    path.write_text(toml)
    code, err = _cli([command, "--config", str(path), "--out", str(tmp_path / "o")])
    _assert_cli_outcome(command, code, err)
    assert code == 2 and re.search(message, err), err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["montecarlo", "--preset", "bogus"], r"invalid choice: 'bogus' \(choose from 'default'"),
        (["tune", "--preset", "bogus", "--out", "o"], r"preset must be one of \['default', 'qu"),
        (["tune", "--out", "o", "--bogus"], "unrecognized arguments: --bogus"),
        (["example", "9.9"], r"example must be one of \['3.1'"),
        (["nope"], "invalid choice: 'nope'"),
    ],
)
def test_bad_command_lines_are_one_line_and_exit_2(argv, message, capsys):
    import re

    try:
        code = cli.main(argv)
    except SystemExit as exit:  # argparse's own errors
        code = exit.code
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and re.search(message, err), err


def test_a_directory_or_a_missing_file_as_config_is_one_line(tmp_path):
    for command in ("tune", "montecarlo"):
        for path in (tmp_path, tmp_path / "missing.toml"):
            code, err = _cli([command, "--config", str(path), "--out", str(tmp_path / "o")])
            assert code == 2 and err.count("\n") == 1 and str(path) in err, err
