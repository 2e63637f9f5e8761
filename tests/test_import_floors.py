"""The package is built in floors: a module imports from its own package and from strictly
lower floors only, never sideways (another package of its own floor) and never upwards.

Every module under ``prefdist/`` is parsed (nothing is imported), and every ``import`` in it
counts: at module level, inside functions, under ``if TYPE_CHECKING:``; relative imports are
resolved against the module's package.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

# Floors, lowest first. Keys are dotted names; a module belongs to the longest key that is a
# prefix of its name. A module no key covers is itself an error (add its package here).
FLOORS: dict[str, int] = {
    "prefdist": 0,  # the root package: only __version__
    "prefdist.core": 0,
    "prefdist.v1": 0,  # generated from proto/
    "prefdist.envs": 1,
    "prefdist.labels": 1,
    "prefdist.reward": 1,
    "prefdist.rl": 2,
    "prefdist.queries": 2,
    "prefdist.render": 3,
    "prefdist.services": 4,
    "prefdist.runtime": 5,
    "prefdist.integrations": 5,  # wrappers for RL code outside prefdist (a client)
    "prefdist.cli": 6,
    "prefdist.__main__": 6,
}
# Keys that are one unit with another key of their floor (may import each other).
SAME_UNIT: dict[str, str] = {"prefdist.__main__": "prefdist.cli"}

# (importing file, imported package) pairs tolerated for now.
ALLOWED: set[tuple[str, str]] = set()

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "prefdist"


class Violation(NamedTuple):
    path: str  # relative to the repository root, with forward slashes
    line: int
    target: str  # the imported module
    from_floor: int
    to_floor: int
    reason: str

    def __str__(self) -> str:
        return (f"{self.path}:{self.line}: imports {self.target} ({self.reason}:"
                f" floor {self.from_floor} -> floor {self.to_floor})")


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def unit_of(name: str) -> str | None:
    """The FLOORS key ``name`` belongs to: the longest key that is ``name`` or a prefix of it."""
    best: str | None = None
    for key in FLOORS:
        if (name == key or name.startswith(key + ".")) and (best is None or len(key) > len(best)):
            best = key
    return SAME_UNIT.get(best, best) if best is not None else None


def imported_modules(tree: ast.AST, module: str, is_package: bool,
                     known: set[str]) -> Iterator[tuple[int, str]]:
    """(line, module) for every import of a ``prefdist`` module anywhere in ``tree``."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".")
                if node.level > 1:
                    base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join(p for p in [*base_parts, node.module or ""] if p)
            else:
                base = node.module or ""
            for alias in node.names:
                # ``from pkg import submodule`` imports the submodule.
                candidate = f"{base}.{alias.name}"
                yield node.lineno, candidate if candidate in known else base


def violations(root: Path) -> list[Violation]:
    """Every import in ``root/prefdist`` that breaks the floors, in file and line order."""
    files = sorted((root / PACKAGE).rglob("*.py"))
    known = {module_name(root, f) for f in files}
    found: list[Violation] = []
    for path in files:
        rel = path.relative_to(root).as_posix()
        module = module_name(root, path)
        own = unit_of(module)
        if own is None:
            found.append(Violation(rel, 0, module, -1, -1, "module in no floor of FLOORS"))
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=rel)
        imports = sorted(set(imported_modules(tree, module, path.name == "__init__.py", known)))
        for line, target in imports:
            if target != PACKAGE and not target.startswith(PACKAGE + "."):
                continue
            to = unit_of(target)
            if to is None:
                found.append(Violation(rel, line, target, FLOORS[own], -1, "not in FLOORS"))
                continue
            if to == own or any(
                rel == a and (target == t or target.startswith(t + ".")) for a, t in ALLOWED
            ):
                continue
            a, b = FLOORS[own], FLOORS[to]
            if b > a:
                found.append(Violation(rel, line, target, a, b, "upward"))
            elif b == a:
                found.append(Violation(rel, line, target, a, b, f"sideways, {own} -> {to}"))
    return found


def test_every_import_goes_to_a_lower_floor() -> None:
    found = violations(ROOT)
    assert not found, "imports that break the floors:\n" + "\n".join(map(str, found))


def test_allow_list_entries_are_still_needed() -> None:
    """An allowed import that is gone should leave ALLOWED too."""
    files = sorted((ROOT / PACKAGE).rglob("*.py"))
    known = {module_name(ROOT, f) for f in files}
    for path_str, target in ALLOWED:
        path = ROOT / path_str
        tree = ast.parse(path.read_text(encoding="utf-8"))
        targets = {t for _, t in imported_modules(tree, module_name(ROOT, path),
                                                   path.name == "__init__.py", known)}
        assert any(t == target or t.startswith(target + ".") for t in targets), (
            f"{path_str} no longer imports {target}: remove it from ALLOWED")


def test_the_check_catches_planted_violations(tmp_path: Path) -> None:
    pkg = tmp_path / PACKAGE
    for sub in ("core", "envs", "labels", "queries"):
        (pkg / sub).mkdir(parents=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "core" / "types.py").write_text("X = 1\n")
    (pkg / "queries" / "segments.py").write_text("X = 1\n")
    (pkg / "envs" / "recorder.py").write_text(
        "from prefdist.core.types import X\n"  # fine: lower floor
        "from . import recorder\n"  # fine: own package
        "def f():\n"
        "    from ..queries.segments import X\n"  # upward, relative, in a function
        "    import prefdist.labels\n"  # sideways
    )
    found = violations(tmp_path)
    assert [(v.path, v.line, v.target, v.from_floor, v.to_floor) for v in found] == [
        ("prefdist/envs/recorder.py", 4, "prefdist.queries.segments", 1, 2),
        ("prefdist/envs/recorder.py", 5, "prefdist.labels", 1, 1),
    ]
