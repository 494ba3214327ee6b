"""The machine a benchmark ran on: CPUs, kernel, versions, git revision, load average."""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

from .record import emit

ROOT = Path(__file__).resolve().parents[3]  # the repository (scripts/bench's parent's parent)


def machine() -> dict:
    import can
    import cantools
    import numpy
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return emit("machine", nproc=os.cpu_count(), affinity=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                else None, cpu=cpu, kernel=platform.release(), python=platform.python_version(),
                numpy=numpy.__version__, python_can=can.__version__, cantools=cantools.__version__,
                loadavg_start=list(os.getloadavg()), git=git_rev(), date=time.strftime("%Y-%m-%d %H:%M:%S %Z"))


def git_rev() -> str | None:
    try:
        rev = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True).stdout.strip()
        return rev + ("+dirty" if dirty else "") if rev else None
    except OSError:
        return None
