"""The committed generated modules match what protoc makes of the .proto files now."""

from pathlib import Path

import pytest

from schemas.generate import PROTO_FILES, SCHEMAS_DIR, generate


def test_committed_modules_are_fresh(tmp_path: Path):
    pytest.importorskip("grpc_tools")
    produced = generate(tmp_path)
    assert len(produced) == 2 * len(PROTO_FILES)
    for fresh in produced:
        committed = SCHEMAS_DIR / fresh.name
        assert committed.is_file(), f"{committed} is missing: run python -m schemas.generate"
        assert committed.read_text() == fresh.read_text(), (
            f"{committed.name} is stale: run python -m schemas.generate and commit the result"
        )


def test_schemas_imports_nothing_of_ours():
    for path in SCHEMAS_DIR.glob("*.py"):
        text = path.read_text()
        for pkg in ("services", "sim", "irm_model"):
            assert f"from {pkg}" not in text and f"import {pkg}" not in text, f"{path.name} imports {pkg}"
