"""The import graph of ``pipeline/`` holds the house rules (issue #17), read with ``ast``
(:mod:`tests.structure`; ``python -m tests.structure --list`` prints every item)."""

from __future__ import annotations

import ast

import pytest

from tests.structure import REPO, against_flow, cycles, figures, imports, in_function_all, modules


@pytest.fixture(scope="module")
def graph() -> dict:
    return figures()


def test_no_import_cycles(graph):
    assert graph["cycles_all"] == [], graph["cycles_all"]


def test_no_import_against_the_data_flow(graph):
    bad = [f"{e.src}:{e.line} -> {e.dst}" for e in graph["against_flow"]]
    assert bad == [], bad


def test_no_private_name_imported_across_modules(graph):
    bad = [f"{e.src}:{e.line} -> {e.dst} {e.private}" for e in graph["private"]]
    assert bad == [], bad


def test_every_import_inside_a_function_says_why():
    # Every import statement inside a function, of any module (the pipeline's, the standard
    # library's, a third party's), car/ and the nightly batch included: each one needs its reason
    # (libsumo's one simulation per process, a slow or optional library) in a comment above it.
    todo = [f"{src}:{line}" for src, line, ok in in_function_all() if not ok]
    assert todo == [], todo


def test_the_counter_sees_what_it_counts(tmp_path):
    """The counter on a small package of its own: a cycle, an arrow against the flow, a private
    name and an import inside a function are each found."""
    pkg = tmp_path / "pipeline"
    (pkg / "network").mkdir(parents=True)
    (pkg / "ingest").mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "network" / "__init__.py").write_text("")
    (pkg / "ingest" / "__init__.py").write_text("")
    (pkg / "network" / "a.py").write_text("from pipeline.ingest.b import _hidden\n")
    (pkg / "ingest" / "b.py").write_text("_hidden = 1\n\ndef f():\n    from pipeline.network import a\n\n"
                                       "def g():\n    import json\n\ndef h():\n    # why\n    import csv\n")
    mods = modules(tmp_path)
    edges = imports(mods)
    assert cycles(edges) == [["pipeline.ingest.b", "pipeline.network.a"]]
    assert [(e.src, e.dst) for e in against_flow(edges)] == [("pipeline.network.a", "pipeline.ingest.b")]
    assert [e.private for e in edges if e.private] == [("_hidden",)]
    assert {(e.src, e.line, e.explained) for e in edges if e.in_function} == {("pipeline.ingest.b", 4, False)}
    # Every import inside a function, the standard library's too; a comment above explains one.
    assert in_function_all(tmp_path) == [("pipeline.ingest.b", 4, False), ("pipeline.ingest.b", 7, False),
                                         ("pipeline.ingest.b", 11, True)]


def test_no_test_imports_bench():
    bad = []
    for p in sorted((REPO / "tests").glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{p.name}:{node.lineno}" for n in names if n == "bench" or n.startswith("bench.")]
    assert bad == [], bad


def test_no_test_module_imports_another():
    """What tests share lives in conftest.py, its plugins and helper modules, never in a test
    module (importing one runs its module-level set-up and hides its fixtures' origin)."""
    bad = []
    for p in sorted((REPO / "tests").glob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{p.name}:{node.lineno} {n}" for n in names if n.startswith("tests.test_")]
    assert bad == [], bad
