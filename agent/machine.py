"""The machine a run measures its wall clock on. Wall-clock figures compare only between runs
on the same kind of CPU (a planning step took 2.4x as long on an AVX2 EPYC as on an AMX Xeon,
docs/benchmarks.md), so each run records what every start and resume of it ran on."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def cpu_name() -> str:
    """The CPU's model name (`/proc/cpuinfo` on Linux), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def describe() -> dict[str, object]:
    import torch

    from agent.core.config import native_bf16

    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "native_bf16": native_bf16(),
    }
