"""Shared fixtures of the network tests."""

import pytest
import torch


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: these tensors are small, and on shared cores a second thread's barrier
    waits cost far more than it gains (it is also what makes training runs comparable)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def scene():
    """The shared toy scene (``tests/nn/toy.py``), built once per test module."""
    from tests.nn.toy import toy_scene

    return toy_scene()
