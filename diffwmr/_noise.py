"""The rollout's noise: a counter-based generator computed elementwise inside the scan — the
one performance trick of the noise, kept apart.

``jax.random.normal`` inside a batched scan splits and folds keys step by step and draws
(B, 3) blocks through reshapes and concatenations that XLA:CPU does not fuse into the loop's
kernel (the layout rule of :mod:`diffwmr._xla`): measurement noise made a Monte Carlo study
≈ 30× slower than its dynamics (experiments/bench/noise.md). Here every draw is a pure
function of ``(scenario key, step, block)``: the 20-round Threefry-2x32 hash (Salmon et al.
2011, "Parallel random numbers: as easy as 1, 2, 3"; the function of JAX's default
generator, :func:`jax.extend.random.threefry_2x32`, bit for bit) on uint32 scalars, then the
exact Box–Muller transform of its two words. Only 32-bit adds, rotations and xors, one
``log``, ``sqrt``, ``cos`` and ``sin`` a pair: XLA fuses them into the step's loop and
vectorises them across scenarios like the dynamics.

A scenario's draws depend on its own key and the step only, so they do not change with the
batch, its chunking, its tiling (:mod:`diffwmr._tiles`) or the number of devices. Each
stage has its own blocks of the counter, so turning one stage on or off changes no other
stage's draws; a stage whose σ is exactly zero is absent (:func:`resolve`): nothing drawn.

Uniforms take 24 bits in float32 and 32 bits in float64; the radius ``√(−2 ln u)`` then
reaches 5.8σ (float32) or 6.7σ (float64): a normal lies beyond with probability 8e-9
(2e-11), which a study of 10⁹ scenario-steps could notice and no tail of a metric does.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from diffwmr._kernels import materialised, sincos

ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
"""Threefry-2x32's rotation constants, four rounds each, alternating (Random123)."""
PARITY = 0x1BD11BDA
"""Threefry's key-schedule constant: the third key word is ``k0 ^ k1 ^ PARITY``."""

BLOCKS = {"measurement": 0, "slip": 2, "process": 3}
"""Each stage's first counter block; a block gives two normals (measurement: blocks 0–1,
slip: 2, process: 3–4)."""


def threefry2x32(k0, k1, c0, c1):
    """Threefry-2x32 with 20 rounds of the key ``(k0, k1)`` and counter ``(c0, c1)``, uint32
    arrays elementwise → two uint32 words (the hash of :func:`jax.extend.random.threefry_2x32`)."""
    ks = (k0, k1, k0 ^ k1 ^ jnp.uint32(PARITY))
    x0, x1 = c0 + ks[0], c1 + ks[1]
    for i in range(5):
        for r in ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = ((x1 << jnp.uint32(r)) | (x1 >> jnp.uint32(32 - r))) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x0, x1


def key_words(key):
    """The two uint32 words of a PRNG key (a typed ``jax.random.key`` or a raw uint32 key);
    a key of more words (``rbg``) folds its even and its odd words by xor; None for None.

    Taken before the scan (:func:`diffwmr.simulate`): a batch of typed keys read inside the
    loop ran the noisy rollout 30× slower; as two (B,) words it runs at the dynamics' speed."""
    if key is None:
        return None
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    words = jnp.asarray(key, jnp.uint32).reshape(-1)
    k0, k1 = words[0], words[1]
    for i in range(2, words.shape[0], 2):
        k0, k1 = k0 ^ words[i], k1 ^ words[i + 1]
    return k0, k1


def _unit(word, dtype, *, open_zero):
    """A uniform of ``word``'s top 24 (float32) or 32 (float64) bits: in (0, 1] with
    ``open_zero``, else in [0, 1)."""
    bits = 24 if jnp.finfo(dtype).nmant < 32 else 32
    u = (word >> jnp.uint32(32 - bits)).astype(dtype)
    return (u + 1 if open_zero else u) * dtype(2.0**-bits)


def normals(words, step, block, count, dtype):
    """``count`` independent N(0, 1) draws (a tuple of scalars of ``dtype``) of step ``step``
    from counter blocks ``block, block + 1, …`` of a key's :func:`key_words`: Box–Muller of
    each block's two words (``√(−2 ln u₀)·(cos, sin)(2π u₁)``)."""
    dtype = jnp.dtype(dtype).type
    k0, k1 = words
    step = jnp.asarray(step).astype(jnp.uint32)
    out = []
    for b in range(math.ceil(count / 2)):
        w0, w1 = threefry2x32(k0, k1, step, jnp.uint32(block + b))
        radius = jnp.sqrt(-2 * jnp.log(_unit(w0, dtype, open_zero=True)))
        sin, cos = sincos(dtype(2 * math.pi) * _unit(w1, dtype, open_zero=False))
        out += [radius * cos, radius * sin]
    return tuple(materialised(z) for z in out[:count])


def _scaled(sigma, words, step, stage, dtype, scale=1.0):
    draws = normals(words, step, BLOCKS[stage], np.shape(sigma)[0], dtype)
    sigma = jnp.asarray(sigma, dtype)
    return tuple(sigma[i] * scale * z for i, z in enumerate(draws))


def measured(sigma, words, step, pose):
    """The measured pose at step ``step``: ``pose`` (a :class:`~diffwmr.layout.Posture` of
    scalars) plus ``sigma`` (3,) times normals (m, m, rad); ``pose`` itself if ``sigma`` is
    None."""
    if sigma is None:
        return pose
    errors = _scaled(sigma, words, step, "measurement", pose[0].dtype)
    return type(pose)(*(c + e for c, e in zip(pose, errors)))


def slip(sigma, words, step, dtype):
    """The factors ``1 + sigma ξ`` (``sigma`` (2,), relative) of the applied command at step
    ``step``, or None if ``sigma`` is None."""
    if sigma is None:
        return None
    return tuple(1 + e for e in _scaled(sigma, words, step, "slip", dtype))


def kicked(sigma, words, step, dt, pose):
    """``pose`` (three scalars) after the Brownian kick of step ``step``: ``sigma √dt ξ``
    (``sigma`` (3,) in m/√s, m/√s, rad/√s); ``pose`` itself if ``sigma`` is None."""
    if sigma is None:
        return pose
    kicks = _scaled(sigma, words, step, "process", pose[0].dtype, jnp.sqrt(dt))
    return tuple(c + e for c, e in zip(pose, kicks))


def _is_zero(sigma):
    """Whether ``sigma`` is a concrete array of zeros (a traced one never is)."""
    if sigma is None or isinstance(sigma, jax.core.Tracer):
        return False
    return not np.any(np.asarray(sigma))


def resolve(noise):
    """``noise`` (a :class:`~diffwmr.simulate.Noise` or None) with every stage whose σ is
    concretely zero made absent, and None if no stage is left: a zero σ draws nothing."""
    if noise is None:
        return None
    noise = noise._replace(**{k: None for k, s in noise._asdict().items() if _is_zero(s)})
    return None if all(s is None for s in noise) else noise
