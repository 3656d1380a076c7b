"""XLA:CPU settings: two applied when diffwmr is imported (before JAX starts its backend:
the loop threshold below and the vector width, :data:`VECTOR_FLAG`), two the command line
applies (:func:`use_every_core`, :func:`use_compilation_cache`).

XLA:CPU runs a ``while`` loop kernel by kernel — one launch per fusion per step, ≈ 1 µs each —
unless the loop's state is smaller than ``xla_cpu_small_while_loop_byte_threshold``; then the
whole loop is compiled as one kernel. A rollout of up to a few thousand scenarios (or a
reduced one, ``simulate(..., accumulate=...)``, of tens of thousands) has a state of a few
MiB: raising the threshold to 16 MiB made 1024 reduced rollouts ≈ 3–4× faster and a tuning
objective of 3200 ≈ 1.8× (experiments/bench/NOTES.md). It changes how loops are compiled,
not what they compute. (A loop over tiles of such loops is kept out of it: :mod:`diffwmr._tiles`.)

The flag goes into ``XLA_FLAGS`` only if that does not already set
``xla_backend_extra_options``, and not at all with ``DIFFWMR_XLA_FLAGS=0``. It has no effect
if JAX's backend was started before diffwmr was imported.

**The layout rule** (cited wherever it shapes a carry): state carried through a batched
``lax.scan`` is kept as separate scalars — the pose as ``(x, y, φ)``, each command channel
apart — not as (2,) or (3,) vectors. A small vector carried by a batched loop is rebuilt by a
concatenation every step, which XLA:CPU neither fuses nor vectorises, and the shared work
(``sin φ``, ``cos φ``, the tracking error …) is re-evaluated once per component: measured 8x
slower rollouts with a saturation stage, and a step no longer one multi-output loop. The laws,
models and actuator keep it too (:mod:`diffwmr.layout`): indexing a (3,) pose compiles to
``[B, 3]`` pads in reverse mode.

A loop compiled as one kernel runs on one thread. :func:`use_every_core` asks XLA:CPU for one
device per usable core, so that scenario batches sharded over ``jax.devices()`` (tuning
objectives, Monte Carlo studies) run on every core: ≈ 1.8× on 2 cores
(experiments/bench/NOTES.md). The ``diffwmr`` command does it; it is not done on import,
because it changes ``jax.devices()`` for the whole process.
"""

from __future__ import annotations

import os

SMALL_WHILE_LOOP_BYTES = 16 * 2**20
FLAG = (
    f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_WHILE_LOOP_BYTES}"
)

VECTOR_FLAG = "--xla_cpu_prefer_vector_width=512"
"""XLA:CPU emits 256-bit vectors by default even where the CPU has 512-bit ones (AVX-512:
8 float32 lanes, not 16). Asked for 512, the reduced 3.9 rollout on a 2-core AMD EPYC with
AVX-512 ran 1.8–3.6× faster against the C kernel of experiments/bench/anchor_c.py (float32
0.35–0.55 → 0.97–1.26×, float64 0.24–0.64 → 0.57–1.07×, same process, interleaved), and the
noise generator (:mod:`diffwmr._noise`) ≈ 2×. A CPU without AVX-512 keeps its widest vectors."""


def _add_flag(environ, flag, unless):
    """Append ``flag`` to ``XLA_FLAGS`` unless those mention ``unless`` or the user opted out
    (``DIFFWMR_XLA_FLAGS=0``); whether it was added."""
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("DIFFWMR_XLA_FLAGS", "1") == "0" or unless in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True


def configure(environ=os.environ):
    """Add :data:`FLAG` to ``XLA_FLAGS`` unless the user set extra options, and
    :data:`VECTOR_FLAG` unless the user set a vector width; neither if they opted out."""
    _add_flag(environ, FLAG, unless="xla_backend_extra_options")
    _add_flag(environ, VECTOR_FLAG, unless="xla_cpu_prefer_vector_width")


DEVICE_COUNT = "xla_force_host_platform_device_count"


def backends_started():
    """Whether JAX has started its backends. No public API tells, so this is the one place
    that reads JAX's private ``xla_bridge``; where that is gone it answers False (the flags
    may then silently not apply, never fail)."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):
        return False


def use_every_core(environ=os.environ, cores=None):
    """Ask XLA:CPU for one device per usable CPU core (``cores``, default: this process's
    CPU affinity) by adding ``--xla_force_host_platform_device_count`` to ``XLA_FLAGS``,
    unless ``XLA_FLAGS`` sets a device count or ``DIFFWMR_XLA_FLAGS=0``. Call it before
    anything runs on JAX; later it could not take effect and raises RuntimeError. Returns
    the device count asked for, or None. GPU and TPU back ends are unaffected."""
    if backends_started():
        raise RuntimeError(
            "use_every_core() must be called before JAX starts its backend "
            "(before the first JAX computation of the process)"
        )
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if not cores or cores < 2:
        return None
    return cores if _add_flag(environ, f"--{DEVICE_COUNT}={cores}", unless=DEVICE_COUNT) else None


def use_compilation_cache(environ=os.environ):
    """Turn on JAX's persistent compilation cache in ``$XDG_CACHE_HOME/diffwmr/jax``
    (``~/.cache/diffwmr/jax``), so that a command run again skips its compiles; not with
    ``DIFFWMR_COMPILATION_CACHE=0`` or when ``JAX_COMPILATION_CACHE_DIR`` is set (JAX then
    uses that). Returns the directory, or None."""
    off = environ.get("DIFFWMR_COMPILATION_CACHE", "1") == "0"
    if off or "JAX_COMPILATION_CACHE_DIR" in environ:
        return None
    import jax

    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(base, "diffwmr", "jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # all of them
    return path
