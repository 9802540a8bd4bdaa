"""Front-end tests run torch single-threaded: the small ops here are dominated by thread
synchronisation, which on a loaded 2-core machine costs 5-10x (measured: 13 s vs 1.3 s for the
denoiser gradient test). The previous setting is restored afterwards."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _single_threaded_torch():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
