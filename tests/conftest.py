"""Shared pytest set-up: the repository root on sys.path, so tests can `from tests.procs import ...`.

Process helpers for integration tests live in tests/procs.py (see its docstring).
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
