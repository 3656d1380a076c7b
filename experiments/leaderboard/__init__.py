"""What tuning buys, law by law: every trajectory-tracking law of the book (chapter 3.3) tuned
on the figure eight with one training distribution, budget and goals, then stress-tested
book vs tuned gains (``python -m experiments.leaderboard [--quick] --out DIR``).

Modules: :mod:`~experiments.leaderboard.config` (the experiment's config, recorded in
``DIR/config.json``), :mod:`~experiments.leaderboard.run` (tuning, the paired stress study,
the one-axis sweeps, ``leaderboard.json``), :mod:`~experiments.leaderboard.figures`
(``leaderboard.md``, ``robustness.png``, ``paths.png``).
"""
