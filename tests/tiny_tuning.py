"""The default suite's tuning run: the quick preset's method and checks at toy sizes, so
its compiled programs are few and shared (persistent cache) by every test that tunes it.
``--preset quick`` itself runs in the slow set (``-m slow``)."""

import tomllib

TOML = """
[scenarios]
n_train = 8
n_validation = 8
[validation]
n_scenarios = 64
[tuner]
checkpoint_every = 2
[tuner.pso]
particles = 4
generations = 4
chunk = 2
[tuner.gradient]
steps = 6
chunk = 2
learning_rate = 0.1
"""

CONFIG = tomllib.loads(TOML)
