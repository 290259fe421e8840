"""One line describing the machine a run executes on (printed and saved by runs, grids, benchmarks)."""

from __future__ import annotations

import os
import platform


def machine_description() -> str:
    """``<cpu>, <n> CPU cores, <gpu or "no GPU">, torch <version>``."""
    import torch

    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores, {gpu}, torch {torch.__version__}"
