"""Regenerate the Python code for the public API from proto/prefdist/v1/*.proto.

    python tools/gen_proto.py            # writes prefdist/v1/*_pb2.py, *_pb2.pyi, *_pb2_grpc.py
    python tools/gen_proto.py --out DIR  # writes under DIR instead (the staleness test)

Needs grpcio-tools at the version pinned in pyproject.toml's dev extra: other versions write
slightly different files, and tests/test_proto.py fails when the checked-in code differs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "proto"


def proto_files() -> list[Path]:
    return sorted((PROTO_ROOT / "prefdist" / "v1").glob("*.proto"))


def generate(out: Path) -> list[Path]:
    """Run protoc (bundled with grpcio-tools) on every proto file; returns the files written."""
    import grpc_tools
    from grpc_tools import protoc

    out.mkdir(parents=True, exist_ok=True)
    well_known = Path(grpc_tools.__file__).parent / "_proto"
    files = [str(p.relative_to(PROTO_ROOT)) for p in proto_files()]
    args = ["protoc", f"-I{PROTO_ROOT}", f"-I{well_known}", f"--python_out={out}",
            f"--pyi_out={out}", f"--grpc_python_out={out}", *files]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed (see its message above)")
    package = out / "prefdist" / "v1"
    init = package / "__init__.py"
    init.write_text('"""Generated from proto/prefdist/v1 by tools/gen_proto.py; do not edit."""\n')
    return sorted(p for p in package.iterdir() if p.is_file() and p.suffix in (".py", ".pyi"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT,
                        help="root to write prefdist/v1/ under (default: the repository)")
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
