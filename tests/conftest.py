"""Shared by every test: one torch thread and a fixed torch seed.

CI runs on two cores; a test that let torch take both would fight the env and the
subprocesses some tests start (oversubscription slows everything by an order of magnitude).
"""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(previous)
