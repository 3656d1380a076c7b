"""Benchmarks of diffwmr (``python -m experiments.bench``); each table names its host."""

import os
import platform


def host():
    """The CPU's model name (as ``lscpu`` prints it, from ``/proc/cpuinfo``) and core count."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        model = names[0] if names else model
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"
