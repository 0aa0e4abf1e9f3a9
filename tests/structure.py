"""The import graph of ``pipeline/``, read with :mod:`ast`: cycles, arrows against the data flow,
imports inside functions and private names imported across modules.

``python -m tests.structure`` prints the figures (``--list`` every item); ``tests/test_structure.py``
holds the goals. Nothing of the pipeline is imported or run: the files are parsed as text.
:func:`imported_modules` lists what any one file imports (the tests' own rules: no test imports
``conftest``, another test module or ``bench/``).

The data flow runs network -> ingest -> match -> mine -> plan -> validate -> export; a module of an
earlier stage that imports a later stage's module is an arrow against the flow. Modules outside the
seven stages (``db``, ``errors``, ``geometry``, ``constructs``, ``sumo``, ``simulate``, ``nightly``,
``car`` ...) are not ranked, except that the shared core (``CORE``) must not import any stage.

An import inside a function counts as *explained* when a ``#`` comment stands on its line or just
above the block of imports it belongs to (the reason: start-up time, an optional dependency ...).
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: The data-flow order of the stages (a package under ``pipeline`` or a top-level module).
FLOW = ("network", "ingest", "match", "mine", "plan", "validate", "export")
#: Modules every stage may use, which themselves import no stage.
CORE = ("errors", "db", "progress", "safeio", "geometry", "tables", "dask_pool", "keys")


@dataclass(frozen=True)
class Import:
    """One imported pipeline module: where (file, line), what, inside a function or not."""

    src: str
    dst: str
    line: int
    in_function: bool
    explained: bool
    private: tuple[str, ...]


def module_name(path: Path, root: Path) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def modules(root: Path = REPO, package: str = "pipeline") -> dict[str, Path]:
    """Every module of ``package`` (dotted name -> file)."""
    return {module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}


def _resolve(node: ast.ImportFrom, src: str, is_pkg: bool) -> str:
    if not node.level:
        return node.module or ""
    base = src.split(".") if is_pkg else src.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _commented(lines: list[str], lineno: int) -> bool:
    """A ``#`` comment on the import's line, or above the block of imports it stands in."""
    if "#" in lines[lineno - 1]:
        return True
    k = lineno - 2
    while k >= 0 and lines[k].strip().startswith(("import ", "from ")):
        k -= 1
    return k >= 0 and lines[k].strip().startswith("#")


def imports(mods: dict[str, Path], package: str = "pipeline") -> list[Import]:
    """Every import of a pipeline module by a pipeline module."""
    out: list[Import] = []
    for src, path in mods.items():
        text = path.read_text()
        lines = text.splitlines()
        tree = ast.parse(text, str(path))
        is_pkg = path.name == "__init__.py"

        def visit(node: ast.AST, in_fn: bool) -> None:
            for child in ast.iter_child_nodes(node):
                fn = in_fn or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                if isinstance(child, (ast.Import, ast.ImportFrom)):
                    found: list[tuple[str, tuple[str, ...]]] = []
                    if isinstance(child, ast.Import):
                        found = [(a.name, ()) for a in child.names]
                    else:
                        base = _resolve(child, src, is_pkg)
                        private: list[str] = []
                        for a in child.names:
                            sub = f"{base}.{a.name}"
                            if sub in mods:
                                found.append((sub, ()))
                            elif a.name.startswith("_") and not a.name.startswith("__"):
                                private.append(a.name)
                        found.append((base, tuple(private)))
                    for dst, priv in found:
                        if dst == package or dst.startswith(package + "."):
                            while dst not in mods and "." in dst:
                                dst = dst.rsplit(".", 1)[0]
                            if dst in mods and dst != src:
                                out.append(Import(src, dst, child.lineno, in_fn,
                                                  _commented(lines, child.lineno), priv))
                visit(child, fn)

        visit(tree, False)
    return out


def cycles(edges: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.src, set()).add(e.dst)
        graph.setdefault(e.dst, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []
    counter = [0]

    def strong(v: str) -> None:
        # Iterative Tarjan: the graph is small, but recursion depth must not depend on it.
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return sorted(found)


def rank(module: str) -> int | None:
    """Position of a module's stage in ``FLOW`` (None: not a stage)."""
    parts = module.split(".")
    return FLOW.index(parts[1]) if len(parts) > 1 and parts[1] in FLOW else None


def against_flow(edges: list[Import]) -> list[Import]:
    """Imports from an earlier stage (or the shared core) of a later stage's module."""
    bad = []
    for e in edges:
        r_src, r_dst = rank(e.src), rank(e.dst)
        core_src = len(e.src.split(".")) > 1 and e.src.split(".")[1] in CORE
        if r_dst is not None and ((r_src is not None and r_src < r_dst) or core_src):
            bad.append(e)
    return bad


def figures(root: Path = REPO) -> dict:
    mods = modules(root)
    edges = imports(mods)
    top = [e for e in edges if not e.in_function]
    # Python's own kind of cycle: module-level imports only (an import inside a function runs later).
    return {
        "modules": len(mods),
        "cycles_all": cycles(edges),
        "cycles_top_level": cycles(top),
        "against_flow": against_flow(edges),
        "in_function": sorted({(e.src, e.line, e.explained) for e in edges if e.in_function}),
        "private": [e for e in edges if e.private],
        "_mods": mods,
    }


def in_function_all(root: Path = REPO, package: str = "pipeline") -> list[tuple[str, int, bool]]:
    """Every import statement inside a function (any module, stdlib and third-party too)."""
    out = []
    for src, path in modules(root, package).items():
        text = path.read_text()
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text, str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for sub in ast.walk(node):
                    if isinstance(sub, (ast.Import, ast.ImportFrom)):
                        out.append((src, sub.lineno, _commented(lines, sub.lineno)))
    return sorted(set(out))


#: An import written inside a string (code a test or a bench hands to a child ``python -c``).
_CODE_IMPORT = re.compile(r"(?:\bfrom\s+(\.+|\.*\w[\w.]*)\s+import\s+([\w, ]+)|\bimport\s+([\w.]+))")


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """Every module a file imports, as ``(line, dotted name)``: its import statements and the
    imports inside its string constants (code run in a child interpreter counts too).

    ``from a import b`` gives both ``a`` and ``a.b`` (``b`` may be a module); a relative import keeps
    its leading dots (``.conftest``).
    """
    tree = ast.parse(path.read_text(), str(path))
    out: list[tuple[int, str]] = []

    def from_import(line: int, base: str, names: list[str]) -> None:
        out.append((line, base))
        out.extend((line, base + n if base.strip(".") == "" else f"{base}.{n}") for n in names)

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            from_import(node.lineno, "." * node.level + (node.module or ""), [a.name for a in node.names])
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            for m in _CODE_IMPORT.finditer(node.value):
                if m.group(3):
                    out.append((node.lineno, m.group(3)))
                else:
                    from_import(node.lineno, m.group(1), [n.strip() for n in m.group(2).split(",") if n.strip()])
    return sorted(set(out))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.structure", description=__doc__.splitlines()[0])
    ap.add_argument("--list", action="store_true", help="list every cycle, arrow and import, not only counts")
    ap.add_argument("--repo", type=Path, default=REPO, help="another checkout to measure (default: this one)")
    args = ap.parse_args(argv)
    f = figures(args.repo)
    infn = in_function_all(args.repo)
    print(f"modules                         {f['modules']}")
    print(f"cycles (all imports)            {len(f['cycles_all'])}")
    print(f"cycles (module-level imports)   {len(f['cycles_top_level'])}")
    print(f"imports against the data flow   {len(f['against_flow'])}")
    print(f"private names across modules    {len(f['private'])}")
    print(f"imports inside functions        {len(infn)}  (unexplained: {sum(not x for _, _, x in infn)})")
    if args.list:
        for c in f["cycles_all"]:
            print("cycle    ", " <-> ".join(c))
        for e in f["against_flow"]:
            print("against  ", f"{e.src}:{e.line} -> {e.dst}")
        for e in f["private"]:
            print("private  ", f"{e.src}:{e.line} -> {e.dst} {', '.join(e.private)}")
        for src, line, ok in infn:
            path = f["_mods"][src]
            print("in-func  ", f"{path.relative_to(args.repo)}:{line}", "" if ok else "(no reason given)",
                  path.read_text().splitlines()[line - 1].strip())
    return 0


if __name__ == "__main__":
    sys.exit(main())
