"""What every benchmark prints about the machine it ran on (figures depend on the CPU:
oneDNN's int8 convolutions are several times faster where the CPU has AMX)."""

from __future__ import annotations

import os
import platform


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` says."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line() -> str:
    """One line: CPU model, cores, load average, library versions, torch threads."""
    import numba
    import torch
    load = " ".join(f"{v:.2f}" for v in os.getloadavg()) if hasattr(os, "getloadavg") \
        else "n/a"
    return (f"machine: {cpu_model()}, {os.cpu_count()} CPUs, load average {load}; "
            f"python {platform.python_version()}, torch {torch.__version__}, "
            f"numba {numba.__version__}, torch default threads {torch.get_num_threads()}")
