"""The XLA:CPU setting diffwmr applies on import (diffwmr._xla)."""

import os

from diffwmr import _xla


def test_the_small_while_loop_threshold_is_added_to_xla_flags():
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/x"}
    _xla.configure(env)
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {_xla.FLAG}"
    _xla.configure(env)  # idempotent: the options are there now
    assert env["XLA_FLAGS"].count("xla_backend_extra_options") == 1


def test_user_extra_options_and_the_opt_out_are_respected():
    mine = {"XLA_FLAGS": "--xla_backend_extra_options=a=1"}
    _xla.configure(mine)
    assert mine == {"XLA_FLAGS": "--xla_backend_extra_options=a=1"}
    off = {"DIFFWMR_XLA_FLAGS": "0"}
    _xla.configure(off)
    assert "XLA_FLAGS" not in off


def test_importing_diffwmr_configured_this_process():
    assert "xla_cpu_small_while_loop_byte_threshold" in os.environ.get("XLA_FLAGS", "")
