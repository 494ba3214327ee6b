#!/usr/bin/env python3
"""The structure drawing of the tree: which package imports which, read from the import statements of every
source file (lazy imports inside functions included), drawn as a Mermaid graph in README.md between the
``structure`` markers.  ``python scripts/structure.py`` prints the graph; ``--write`` puts it into README.md;
``--check`` exits 1 if README.md's drawing is not what the tree gives or the modules import in a circle.

tests/test_layout.py runs ``--check``'s function and checks the layers on the same graph."""

from __future__ import annotations

import argparse
import ast
import functools
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# package -> its top folder (each folder holds the package of its import name)
PACKAGES = {"hrg_wire": "dbc", "hrg_node": "node", "hrg_emulator": "emulator", "hrg_controller": "controller",
            "hrg_rig": "rig", "can_localbus": "localbus"}
# the packages drawn as their own boxes: the top ones and the rig's subpackages
DRAWN = (*PACKAGES, "hrg_rig.harness", "hrg_rig.commands", "hrg_rig.campaign", "hrg_rig.bench")
BEGIN = "<!-- structure: begin (scripts/structure.py --write draws it) -->"
END = "<!-- structure: end -->"


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the project's packages: dotted name -> file."""
    found = {}
    for package, folder in PACKAGES.items():
        base = root / folder
        for path in sorted((base / package).rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


@functools.lru_cache(maxsize=4)
def imports(root: Path = ROOT) -> dict[str, frozenset[str]]:
    """Module -> the project's modules it imports (``from pkg import mod`` counts as ``pkg.mod`` alone)."""
    mods = modules(root)
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    up = package.split(".")[:len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                subs = [f"{base}.{a.name}" for a in node.names if f"{base}.{a.name}" in mods]
                targets = subs if len(subs) == len(node.names) else [base, *subs]
            else:
                continue
            for target in targets:
                while target and target not in mods:  # an attribute path: its module
                    target = target.rpartition(".")[0]
                if target and target != name:
                    edges[name].add(target)
    return {name: frozenset(targets) for name, targets in edges.items()}


def box(module: str) -> str:
    """The drawn package a module belongs to."""
    return max((p for p in DRAWN if module == p or module.startswith(p + ".")), key=len)


def package_edges(root: Path = ROOT) -> set[tuple[str, str]]:
    """(importing, imported) between the drawn packages."""
    return {(box(a), box(b)) for a, targets in imports(root).items() for b in targets if box(a) != box(b)}


def package_circles(root: Path = ROOT) -> list[tuple[str, str]]:
    """Pairs of drawn packages that import each other."""
    edges = package_edges(root)
    return sorted((a, b) for a, b in edges if (b, a) in edges and a < b)


def circles(root: Path = ROOT) -> list[list[str]]:
    """The modules that import each other in a circle (strongly connected components of more than one)."""
    edges = imports(root)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def drawing(root: Path = ROOT) -> str:
    """The Mermaid graph: importing package -> imported package, the rig on top."""
    ids = {p: p.replace(".", "_") for p in DRAWN}
    lines = ["```mermaid", "graph TD"]
    for p in DRAWN:
        folder = PACKAGES.get(p, "rig/" + p.replace(".", "/")) + ("" if p.endswith("harness") else "/")
        lines.append(f'    {ids[p]}["{p}<br/>{folder}"]')
    for a, b in sorted(package_edges(root)):
        lines.append(f"    {ids[a]} --> {ids[b]}")
    lines.append("```")
    return "\n".join(lines)


def readme_block(path: Path = ROOT / "README.md") -> str:
    """The drawing README.md has between the markers (:func:`hrg_rig.readme.read_between`)."""
    from hrg_rig.readme import read_between
    return read_between(path, BEGIN, END)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/structure.py", description=__doc__.splitlines()[0])
    p.add_argument("--write", action="store_true", help="put the drawing into README.md between the markers")
    p.add_argument("--check", action="store_true", help="exit 1 if README.md's drawing is stale or modules "
                   "import in a circle")
    a = p.parse_args(argv)
    if not (a.write or a.check):
        print(drawing())
        return 0
    from hrg_rig.readme import write_between
    readme = ROOT / "README.md"
    try:
        current = readme_block(readme)
    except ValueError as exc:
        print(f"scripts/structure.py: error: {exc}", file=sys.stderr)
        return 2
    if a.write:
        write_between(readme, BEGIN, END, drawing())
        return 0
    if a.check:
        bad = [f"modules import in a circle: {', '.join(c)}" for c in circles()]
        if current != drawing():
            bad.append("README.md's structure drawing is stale: run python scripts/structure.py --write")
        for line in bad:
            print(f"scripts/structure.py: {line}", file=sys.stderr)
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
