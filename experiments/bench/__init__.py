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


def isa():
    """The widest x86 vector ISA this CPU reports (``/proc/cpuinfo`` flags): ``AVX-512``
    (with ``avx512f``), ``AVX2``, ``SSE2`` …, or the machine name elsewhere."""
    try:
        with open("/proc/cpuinfo") as f:
            rows = (line.split(":", 1)[1].split() for line in f if line.startswith("flags"))
            flags = next(rows, [])
    except OSError:
        flags = []
    for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse2", "SSE2")):
        if flag in flags:
            return name
    return platform.machine()
