"""Suite-wide settings: tests use tiny tensors, where one torch thread is fastest and deterministic
(with 2 threads on a loaded 2-core machine small ops ran up to 20x slower)."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _single_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
