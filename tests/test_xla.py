"""The XLA:CPU settings diffwmr applies on import and on the command line (diffwmr._xla)."""

import os

import pytest

from diffwmr import _xla


def test_the_small_while_loop_threshold_is_added_to_xla_flags():
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    _xla.configure(env)
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {_xla.FLAG} {_xla.VECTOR_FLAG}"
    _xla.configure(env)  # idempotent: the options are there now
    assert env["XLA_FLAGS"].count("xla_backend_extra_options") == 1
    assert env["XLA_FLAGS"].count("xla_cpu_prefer_vector_width") == 1


def test_user_extra_options_and_the_opt_out_are_respected():
    mine = {"XLA_FLAGS": "--xla_backend_extra_options=a=1 --xla_cpu_prefer_vector_width=256"}
    _xla.configure(mine)
    assert mine == {
        "XLA_FLAGS": "--xla_backend_extra_options=a=1 --xla_cpu_prefer_vector_width=256"
    }
    off = {"DIFFWMR_XLA_FLAGS": "0"}
    _xla.configure(off)
    assert "XLA_FLAGS" not in off


def test_importing_diffwmr_configured_this_process():
    assert "xla_cpu_small_while_loop_byte_threshold" in os.environ.get("XLA_FLAGS", "")
    assert "xla_cpu_prefer_vector_width" in os.environ.get("XLA_FLAGS", "")


def test_every_core_gets_a_cpu_device_unless_the_user_chose(monkeypatch):
    from jax._src import xla_bridge

    # as in a process that has not run anything on JAX yet (this one has)
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    env = {"XLA_FLAGS": _xla.FLAG}
    assert _xla.use_every_core(env, cores=4) == 4
    assert env["XLA_FLAGS"] == f"{_xla.FLAG} --xla_force_host_platform_device_count=4"
    mine = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    assert _xla.use_every_core(mine, cores=4) is None
    assert mine == {"XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    off = {"DIFFWMR_XLA_FLAGS": "0"}
    assert _xla.use_every_core(off, cores=4) is None and off == {"DIFFWMR_XLA_FLAGS": "0"}
    one = {}
    assert _xla.use_every_core(one, cores=1) is None and one == {}


def test_every_core_is_refused_once_the_backend_runs(monkeypatch):
    from jax._src import xla_bridge

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    with pytest.raises(RuntimeError, match="before JAX starts its backend"):
        _xla.use_every_core({}, cores=4)


def test_the_one_private_jax_probe_works_on_the_installed_jax():
    """backends_started() is the only reader of jax._src: on the installed jax it must see
    this process's running backend (it would answer False, silently, if jax moved it)."""
    import jax.numpy as jnp

    jnp.zeros(1).block_until_ready()
    assert _xla.backends_started() is True


def test_the_compilation_cache_goes_to_the_user_cache_unless_opted_out(monkeypatch, tmp_path):
    import jax

    before = jax.config.jax_compilation_cache_dir
    try:
        path = _xla.use_compilation_cache({"XDG_CACHE_HOME": str(tmp_path)})
        assert path == str(tmp_path / "diffwmr" / "jax")
        assert jax.config.jax_compilation_cache_dir == path
        assert _xla.use_compilation_cache({"DIFFWMR_COMPILATION_CACHE": "0"}) is None
        assert _xla.use_compilation_cache({"JAX_COMPILATION_CACHE_DIR": "/x"}) is None
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def test_the_suite_keeps_only_the_compile_flags_the_installed_jaxlib_knows():
    """(tests/conftest.py) An unknown flag would abort every worker: it is left out."""
    from tests.conftest import FAST_COMPILE, _known_flags

    unknown = "--xla_cpu_no_such_flag_in_any_jaxlib=true"
    assert _known_flags((FAST_COMPILE[0], unknown)) == [FAST_COMPILE[0]]
    in_use = os.environ["DIFFWMR_TEST_XLA_FLAGS"].split()
    assert set(in_use) <= set(FAST_COMPILE)
