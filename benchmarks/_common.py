"""What every benchmark prints first: the machine and the software it measured."""

import os
import platform

import numpy as np


def machine_line() -> str:
    import mujoco
    import torch

    return (
        f"machine: {platform.machine()} {os.cpu_count()} cpus, python {platform.python_version()}, "
        f"mujoco {mujoco.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
        f"numpy {np.__version__}, MUJOCO_GL={os.environ.get('MUJOCO_GL')}"
    )
