"""Regenerate the committed Python modules from the .proto files: `python -m schemas.generate`.

The generated `*_pb2.py` / `*_pb2.pyi` are committed so that the package needs no protoc at run
time; `tests/schemas/test_generated.py` regenerates into a temporary folder and fails when the
committed files differ.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from schemas.errors import SchemaError

SCHEMAS_DIR = Path(__file__).resolve().parent
PROTO_FILES: tuple[str, ...] = ("irmpc.proto",)


def generate(out_dir: Path = SCHEMAS_DIR, proto_dir: Path = SCHEMAS_DIR) -> list[Path]:
    """Run protoc (from grpcio-tools) on PROTO_FILES; return the generated files.

    Equivalent to `python -m grpc_tools.protoc -I schemas --python_out=schemas --pyi_out=schemas
    schemas/irmpc.proto`.
    """
    try:
        from grpc_tools import protoc
    except ImportError as exc:  # test extra, not a run-time dependency
        raise SchemaError("grpcio-tools is needed to regenerate: pip install -e '.[test]'") from exc
    out_dir.mkdir(parents=True, exist_ok=True)
    produced: list[Path] = []
    for name in PROTO_FILES:
        args = [
            "grpc_tools.protoc",
            f"-I{proto_dir}",
            f"--python_out={out_dir}",
            f"--pyi_out={out_dir}",
            str(proto_dir / name),
        ]
        rc = protoc.main(args)
        if rc != 0:
            raise SchemaError(f"protoc failed on {name} (exit {rc})")
        stem = name.removesuffix(".proto")
        produced += [out_dir / f"{stem}_pb2.py", out_dir / f"{stem}_pb2.pyi"]
    return produced


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=SCHEMAS_DIR, help="output folder (default: schemas/)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
