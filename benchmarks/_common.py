"""What every benchmark prints first: the machine and the software it measured."""

import os
import platform

import numpy as np


def machine_line(torch_threads: int | None = None) -> str:
    """One line naming the machine and versions; torch_threads: what the runs use, where not this process."""
    from dexsac.compare.report import count  # dexsac first: it sets MUJOCO_GL before mujoco loads

    import mujoco
    import torch

    threads = torch.get_num_threads() if torch_threads is None else torch_threads
    return (
        f"machine: {platform.machine()} {os.cpu_count()} cpus, python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}, torch {torch.__version__} ({count(threads, 'thread')}), "
        f"numpy {np.__version__}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
    )
