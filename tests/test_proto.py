"""The public API's proto files and the code generated from them.

- prefdist/v1 is exactly what tools/gen_proto.py writes now (not stale, nothing extra).
- Every field and enum value is documented by a comment directly above it.
- Every enum starts with ``*_UNSPECIFIED = 0``; every RPC ``X`` takes ``XRequest`` and
  returns ``XResponse``.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROTO_DIR = ROOT / "proto" / "prefdist" / "v1"
GENERATED = ROOT / "prefdist" / "v1"
PROTOS = sorted(PROTO_DIR.glob("*.proto"))


def load_gen_proto() -> ModuleType:
    spec = importlib.util.spec_from_file_location("gen_proto", ROOT / "tools" / "gen_proto.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_there_are_protos() -> None:
    assert {"common.proto", "labeling.proto"} <= {p.name for p in PROTOS}


def test_generated_code_is_not_stale(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    gen_proto = load_gen_proto()
    assert gen_proto.main(["--out", str(tmp_path)]) == 0  # `tools/gen_proto.py --out TMP`
    written = [Path(line) for line in capsys.readouterr().out.splitlines()]
    fresh_dir = tmp_path / "prefdist" / "v1"
    assert written and all(p.parent == fresh_dir for p in written)
    fresh = {p.name: p for p in fresh_dir.iterdir() if p.is_file()}
    checked_in = {p.name: p for p in GENERATED.iterdir() if p.is_file()}
    hint = "run `python tools/gen_proto.py` (with the pinned grpcio-tools) and commit the result"
    missing = sorted(set(fresh) - set(checked_in))
    extra = sorted(set(checked_in) - set(fresh))
    assert not missing, f"prefdist/v1 lacks {missing}: {hint}"
    assert not extra, f"prefdist/v1 holds files no proto generates: {extra}"
    stale = sorted(name for name in fresh
                   if fresh[name].read_bytes() != checked_in[name].read_bytes())
    assert not stale, f"prefdist/v1 is stale: {stale} differ from the protos; {hint}"
    # Every proto has its three generated modules.
    for proto in PROTOS:
        for suffix in ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py"):
            assert proto.stem + suffix in fresh


# -- a simple .proto reader ------------------------------------------------------------------

_BLOCK = re.compile(r"^\s*(message|enum|service|oneof)\s+(\w+)\s*\{")
_FIELD = re.compile(
    r"^\s*(?:(?:repeated|optional)\s+)?(?:map\s*<[^>]+>|[A-Za-z_][\w.]*)\s+(\w+)\s*=\s*\d+"
    r"\s*(?:\[[^\]]*\])?\s*;")
_ENUM_VALUE = re.compile(r"^\s*(\w+)\s*=\s*(-?\d+)\s*(?:\[[^\]]*\])?\s*;")
_RPC = re.compile(r"\brpc\s+(\w+)\s*\(\s*(?:stream\s+)?([\w.]+)\s*\)\s*returns\s*\(\s*"
                  r"(?:stream\s+)?([\w.]+)\s*\)", re.DOTALL)
_SKIP = re.compile(r"^\s*(reserved|option|extensions)\b")


def _strip_comment(line: str) -> str:
    return line.split("//", 1)[0]


def declarations(path: Path) -> list[tuple[str, str, int, str, str]]:
    """(kind, name, line number, enclosing block kind, enclosing block name) for every field
    and enum value; kind is "field" or "enum value"."""
    lines = path.read_text().splitlines()
    stack: list[tuple[str, str]] = []
    found = []
    for number, raw in enumerate(lines, 1):
        line = _strip_comment(raw)
        if not line.strip():
            continue
        block = _BLOCK.match(line)
        if block:
            stack.append((block.group(1), block.group(2)))
        elif stack and not _SKIP.match(line):
            kind, name = stack[-1]
            if kind in ("message", "oneof") and (m := _FIELD.match(line)):
                found.append(("field", m.group(1), number, kind, name))
            elif kind == "enum" and (m := _ENUM_VALUE.match(line)):
                found.append(("enum value", m.group(1), number, kind, name))
            elif kind in ("message", "oneof", "enum") and "{" not in line and "}" not in line:
                raise AssertionError(f"{path.name}:{number}: cannot parse {raw.strip()!r}")
        for _ in range(line.count("}")):
            if stack:
                stack.pop()
    assert not stack, f"{path.name}: unbalanced braces"
    return found


@pytest.mark.parametrize("proto", PROTOS, ids=lambda p: p.name)
def test_every_field_and_enum_value_has_a_comment_above_it(proto: Path) -> None:
    lines = proto.read_text().splitlines()
    undocumented = []
    items = declarations(proto)
    assert items, f"{proto.name}: found no fields"
    for kind, name, number, _, block in items:
        above = lines[number - 2].strip() if number >= 2 else ""
        if not above.startswith("//") or not above[2:].strip():
            undocumented.append(f"{proto.name}:{number}: {kind} {block}.{name} has no "
                                "comment on the line above it")
    assert not undocumented, "\n".join(undocumented)


@pytest.mark.parametrize("proto", PROTOS, ids=lambda p: p.name)
def test_every_enum_starts_with_unspecified_zero(proto: Path) -> None:
    first: dict[str, tuple[str, int]] = {}
    values: dict[str, list[str]] = {}
    lines = proto.read_text().splitlines()
    for kind, name, number, _, block in declarations(proto):
        if kind != "enum value":
            continue
        values.setdefault(block, []).append(name)
        if block not in first:
            value = int(_ENUM_VALUE.match(_strip_comment(lines[number - 1])).group(2))
            first[block] = (name, value)
    problems = [f"{proto.name}: enum {enum} starts with {name} = {value}, not "
                "*_UNSPECIFIED = 0" for enum, (name, value) in first.items()
                if not name.endswith("_UNSPECIFIED") or value != 0]
    assert not problems, "\n".join(problems)
    # Proto3 enum values share their package's scope: each needs its enum's prefix.
    for enum, names in values.items():
        prefix = names[0].removesuffix("UNSPECIFIED")
        clash = [n for n in names if not n.startswith(prefix)]
        assert not clash, f"{proto.name}: enum {enum} values {clash} lack the prefix {prefix}"


@pytest.mark.parametrize("proto", PROTOS, ids=lambda p: p.name)
def test_every_rpc_takes_its_request_and_returns_its_response(proto: Path) -> None:
    text = "\n".join(_strip_comment(line) for line in proto.read_text().splitlines())
    messages = set(re.findall(r"\bmessage\s+(\w+)", text))
    rpcs = _RPC.findall(text)
    assert len(rpcs) == len(re.findall(r"\brpc\s+\w+", text)), f"{proto.name}: unparsed rpc"
    problems = []
    for name, request, response in rpcs:
        if request != f"{name}Request" or response != f"{name}Response":
            problems.append(f"{proto.name}: rpc {name}({request}) returns ({response}); "
                            f"expected ({name}Request) returns ({name}Response)")
        for message in (request, response):
            if message not in messages:
                problems.append(f"{proto.name}: rpc {name} uses {message}, not defined here")
    assert not problems, "\n".join(problems)
    if re.search(r"\bservice\s+\w+", text):
        assert rpcs, f"{proto.name}: a service without RPCs"


def test_the_reader_finds_undocumented_fields(tmp_path: Path) -> None:
    """The checks above are only as good as the parser: feed it a bad file."""
    bad = tmp_path / "bad.proto"
    bad.write_text(
        'syntax = "proto3";\n'
        "message M {\n"
        "  // Documented.\n"
        "  string a = 1;\n"
        "  repeated int64 b = 2;\n"
        "  map<string, int32> c = 3;\n"
        "  oneof kind {\n"
        "    // Documented.\n"
        "    M d = 4;\n"
        "    google.protobuf.Duration e = 5;\n"
        "  }\n"
        "}\n"
        "enum E {\n"
        "  E_FIRST = 0;\n"
        "  // Documented.\n"
        "  E_SECOND = 1;\n"
        "}\n"
        "service S {\n"
        "  rpc Do(DoThing) returns (stream M);\n"
        "}\n")
    found = {(kind, name, line) for kind, name, line, _, _ in declarations(bad)}
    assert found == {("field", "a", 4), ("field", "b", 5), ("field", "c", 6), ("field", "d", 9),
                     ("field", "e", 10), ("enum value", "E_FIRST", 14),
                     ("enum value", "E_SECOND", 16)}
    with pytest.raises(AssertionError, match=r"bad.proto:5: field M.b"):
        test_every_field_and_enum_value_has_a_comment_above_it(bad)
    with pytest.raises(AssertionError, match="starts with E_FIRST"):
        test_every_enum_starts_with_unspecified_zero(bad)
    with pytest.raises(AssertionError, match=r"rpc Do\(DoThing\) returns \(M\)"):
        test_every_rpc_takes_its_request_and_returns_its_response(bad)
