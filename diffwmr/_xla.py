"""XLA:CPU setting applied when diffwmr is imported (before JAX starts its backend).

XLA:CPU runs a ``while`` loop kernel by kernel — one launch per fusion per step, ≈ 1 µs each —
unless the loop's state is smaller than ``xla_cpu_small_while_loop_byte_threshold``; then the
whole loop is compiled as one kernel. A rollout of up to a few thousand scenarios (or a
reduced one, ``simulate(..., accumulate=...)``, of tens of thousands) has a state of a few
MiB: raising the threshold to 16 MiB made 1024 reduced rollouts ≈ 3–4× faster and a tuning
objective of 3200 ≈ 1.8× (experiments/bench/NOTES.md). It changes how loops are compiled,
not what they compute.

The flag goes into ``XLA_FLAGS`` only if that does not already set
``xla_backend_extra_options``, and not at all with ``DIFFWMR_XLA_FLAGS=0``. It has no effect
if JAX's backend was started before diffwmr was imported.
"""

from __future__ import annotations

import os

SMALL_WHILE_LOOP_BYTES = 16 * 2**20
FLAG = (
    f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_WHILE_LOOP_BYTES}"
)


def configure(environ=os.environ):
    """Add :data:`FLAG` to ``XLA_FLAGS`` unless the user set extra options or opted out."""
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("DIFFWMR_XLA_FLAGS", "1") == "0" or "xla_backend_extra_options" in flags:
        return
    environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
