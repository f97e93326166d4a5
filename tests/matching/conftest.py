"""Matching tests run torch on one thread: tiny tensors gain nothing from more, and on a shared
CPU the OpenMP workers of torch's default pool spin-wait, which made these tests ~10x slower."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture(autouse=True, scope="package")
def _one_torch_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
