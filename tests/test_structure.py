"""The import graph of ``pipeline/`` holds the house rules (issue #17), read with ``ast``
(:mod:`tests.structure`; ``python -m tests.structure --list`` prints every item)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.structure import (REPO, against_flow, cycles, figures, imported_modules, imports, in_function_all,
                             modules)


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


def _py_files(*folders: str) -> list[Path]:
    return [p for f in folders for p in sorted((REPO / f).rglob("*.py"))]


def test_no_test_imports_bench():
    bad = [f"{p.name}:{line} {m}" for p in _py_files("tests") for line, m in imported_modules(p)
           if m == "bench" or m.startswith("bench.")]
    assert bad == [], bad


def test_no_module_imports_a_test_module():
    """What tests and benches share lives in conftest.py, its plugins and plain helper modules,
    never in a test module (importing one runs its module-level set-up and hides its fixtures'
    origin): not in a test, not in a bench, not in code a bench hands to a child interpreter."""
    bad = [f"{p.relative_to(REPO)}:{line} {m}" for p in _py_files("tests", "bench", "pipeline", "cli")
           for line, m in imported_modules(p)
           if m.startswith("tests.test_") or (p.parent.name == "tests" and m.startswith(".test_"))]
    assert bad == [], bad


def test_nothing_imports_conftest():
    """Pytest loads conftest.py itself; what a test needs from it is a fixture (an argument), and
    a plain helper lives in tests/support.py. Imported as a module, conftest would be loaded twice
    under two names (``conftest`` and ``tests.conftest``), each with its own state."""
    bad = [f"{p.relative_to(REPO)}:{line} {m}" for p in _py_files("tests", "bench", "pipeline", "cli")
           for line, m in imported_modules(p) if "conftest" in m.split(".")]
    assert bad == [], bad


def test_the_import_lister_sees_strings_and_relative_imports(tmp_path):
    """The lister behind the three rules above finds each way of importing, a child's code too."""
    f = tmp_path / "t.py"
    # Written with IMPORT for the word, so that this test's own strings break none of the rules.
    f.write_text("IMPORT tests.conftest\nfrom . IMPORT conftest\nfrom .conftest IMPORT x\n"
                 "from tests IMPORT test_a\n"
                 "CODE = 'IMPORT json\\nfrom tests.test_b IMPORT f, g\\n'\n"
                 "def h():\n    IMPORT bench.tables\n".replace("IMPORT", "im" + "port"))
    assert imported_modules(f) == [
        (1, "tests.conftest"), (2, "."), (2, ".conftest"), (3, ".conftest"), (3, ".conftest.x"),
        (4, "tests"), (4, "tests.test_a"), (5, "json"), (5, "tests.test_b"), (5, "tests.test_b.f"),
        (5, "tests.test_b.g"), (7, "bench.tables")]
