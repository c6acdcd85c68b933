"""Shared pytest set-up: the repository root on sys.path, so tests can `from tests.procs import ...`.

Process helpers for integration tests live in tests/procs.py (see its docstring).
"""

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module's tests (`pytestmark = pytest.mark.usefixtures(...)`): with
    small batches on a shared 2-core machine, one is much faster than two."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
