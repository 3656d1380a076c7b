"""Tuning against the worst cases found, as ``systune`` tunes against uncertain plants: tune
on a finite set of scenarios, search the candidate's worst cases over the conditions' box
(:func:`diffwmr.falsify.falsify`), add those below the goal to the set, and go on until the
search finds none below it or the rounds end.

The goal is the worst margin found over the box (:func:`diffwmr.running.margin`: the
smallest normalised distance to the success criterion's limits, ``< 0``: a failure): hard,
``worst_margin = m`` (the gains returned have a worst case found ``≥ m``, else none are
returned), or soft (the gains of the best worst case found, the book's included).

The search is :mod:`diffwmr.falsify` (the simulation layer, which ``diffwmr montecarlo
--replay`` uses); this alternation tunes gains, so it sits in the tuning layer.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from diffwmr import falsify as fz
from diffwmr._memo import memoised, value_key
from diffwmr.metrics import Criteria
from diffwmr.scenarios import setup_key
from diffwmr.validation import check_option_int, check_positive


class RobustResult(NamedTuple):
    """What :func:`robust_tune` returns.

    Attributes:
        gains: the gains returned (``None``: no gains met the hard goal).
        met: whether their worst case found meets the goal (soft: ``None``).
        selected: ``"tuned"``, ``"book"`` or ``"none"``.
        book: ``{worst_margin, where}`` of the book gains (``where``: the record found).
        tuned: the same of the last candidate searched.
        rounds: per round ``{round, worst_margin, training, rollouts}`` of its candidate.
    """

    gains: Any
    met: bool | None
    selected: str
    book: dict
    tuned: dict
    rounds: list


def _loss_program(setup, box, criteria, temperature, noise, n):
    """``value_and_grad`` in ``theta`` (log gain factors) of minus the soft-min over ``n``
    scenarios of their soft margins (temperature ``temperature``, normalised margin)."""
    key = ("robust_loss", setup_key(setup), value_key((box, criteria, temperature, noise, n)))

    def make():
        def loss(theta, book, fields):
            gains = jax.tree_util.tree_map(lambda b, t: b * jnp.exp(t), book, theta)
            one = lambda f: fz.judge(setup, box, criteria, temperature, noise, gains, f)[0]
            soft = jax.vmap(one)(fields)
            return temperature * jax.nn.logsumexp(-soft / temperature)

        return jax.jit(jax.value_and_grad(loss))

    return memoised(key, make)


def _searched(found):
    worst = found.records[0]
    return {"worst_margin": worst["margin"], "where": worst, "rollouts": found.rollouts}


def robust_tune(setup, spec, criteria=None, worst_margin=0.0, soft=False, rounds=4, steps=30,
                training=16, budget=1000, restarts=8, learning_rate=0.05, temperature=0.05,
                seed=0, noise="off"):  # fmt: skip
    """Tune ``setup``'s gains against the worst cases of ``spec``'s box (module docstring).

    Args:
        setup: the nominal :class:`~diffwmr.Setup`; its gains (positive numbers) are the
            book's and the start.
        spec: the conditions (:class:`~diffwmr.scenarios.ScenarioSpec`); criteria: the
            success criterion (default ``Criteria()``).
        worst_margin: the hard goal ``m`` (ignored when ``soft``).
        soft: maximise the worst margin found instead.
        rounds: searches of a candidate (the book gains' is the first).
        steps: Adam steps on the training set between searches (gains as log factors).
        training: random scenarios of the box to start the set with.
        budget, restarts: each search's (:func:`diffwmr.falsify.falsify`).
        temperature: the soft-min's over a run and over the set (normalised margin).
    Returns:
        :class:`RobustResult`.
    """
    criteria = Criteria() if criteria is None else criteria
    rounds = check_option_int("rounds", rounds, 1)
    book = setup.gains
    check_positive(book, *book._fields)
    box = fz.box(spec, setup)
    train = fz.random_records(setup, spec, training, seed, noise)
    search = lambda gains: fz.falsify(setup, gains, spec, criteria, budget, restarts, noise, seed=seed)
    book_found = _searched(search(book))
    theta = jax.tree_util.tree_map(lambda b: jnp.zeros_like(jnp.asarray(b, float)), book)
    optimiser = optax.adam(learning_rate)
    state = optimiser.init(theta)
    gains, found, history, best = book, book_found, [], (book_found["worst_margin"], book, book_found)
    for k in range(rounds):
        if k > 0:
            found = _searched(search(gains))
            if found["worst_margin"] > best[0]:
                best = (found["worst_margin"], gains, found)
        history.append({"round": k, "worst_margin": found["worst_margin"],
                        "training": len(train), "rollouts": found["rollouts"]})  # fmt: skip
        if not soft and found["worst_margin"] >= worst_margin:
            break
        if k == rounds - 1:
            break
        train.append({f: found["where"][f] for f in train[0]})  # the worst case found
        fields = fz.fields_of(train, box)
        program = _loss_program(setup, box, criteria, float(temperature), noise, len(train))
        for _ in range(steps):
            _, grad = program(theta, book, fields)
            grad = jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grad)
            update, state = optimiser.update(grad, state)  # descent: the soft-min rises
            theta = optax.apply_updates(theta, update)
        gains = jax.tree_util.tree_map(lambda b, t: jnp.asarray(b, float) * jnp.exp(t), book, theta)
    if soft:
        chosen = "book" if best[1] is book else "tuned"
        return RobustResult(best[1], None, chosen, book_found, found, history)
    if found["worst_margin"] >= worst_margin:
        chosen = "book" if gains is book else "tuned"
        return RobustResult(gains, True, chosen, book_found, found, history)
    if book_found["worst_margin"] >= worst_margin:
        return RobustResult(book, True, "book", book_found, found, history)
    return RobustResult(None, False, "none", book_found, found, history)


def worst_margins(rows):
    """The report's lines of a :class:`RobustResult`: the book's and the tuned gains' worst
    margin found and where it occurs."""
    lines = []
    for label, row in rows:
        w = row["where"]
        where = (
            f"start ({', '.join(f'{v:.3g}' for v in w['start'])}), factors "
            f"{ {k: round(v, 4) for k, v in w['factors'].items()} }, delay {w['delay']}"
        )
        lines.append(f"{label}: worst margin {row['worst_margin']:.4g} at {where}")
    return lines
