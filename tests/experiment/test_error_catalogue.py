"""docs/errors.md cannot drift: every row's test exists, every case of the tests has its row."""

from __future__ import annotations

import ast
import re
from pathlib import Path

from bad_input_cases import CASES, DOCS, catalogue
from test_evaluate_inputs import EVAL_CASES

REPO = DOCS.parents[1]


def _test_functions(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")}


def test_every_row_names_a_test_that_exists():
    rows = catalogue()
    assert len(rows) > 40
    for case, row in rows.items():
        assert row["exit"] in ("0", "2", "130", "143"), case
        if row["test"] == "pending":
            continue
        m = re.fullmatch(r"(tests/[\w/]+\.py)::(test_\w+)(?:\[([\w-]+)\])?", row["test"])
        assert m, f"{case}: test {row['test']!r} is not file::function[case]"
        path = REPO / m.group(1)
        assert path.is_file(), f"{case}: {path} does not exist"
        assert m.group(2) in _test_functions(path), f"{case}: no {m.group(2)} in {path}"
        if m.group(3) is not None:
            assert m.group(3) == case, f"row {case} names the test of case {m.group(3)}"


def test_every_case_has_its_row():
    rows = catalogue()
    for case in (*CASES, *EVAL_CASES):
        assert case in rows, f"case {case} of the tests is not in {DOCS}"
    held = {row["test"] for row in rows.values()}
    for case in CASES:
        assert f"tests/experiment/test_bad_inputs.py::test_bad_input[{case}]" in held
    for case in EVAL_CASES:
        assert f"tests/experiment/test_evaluate_inputs.py::test_evaluate_bad_input[{case}]" in held


def test_each_line_is_one_line_naming_a_file():
    for case, row in catalogue().items():
        if row["test"] == "pending" or row["line"].startswith(("error: …", "(no error")):
            continue
        assert re.fullmatch(r"error: (EXP|OUT)\S*: .+|error: [a-z]+( \(SIGTERM\))?; .+", row["line"]), \
            f"{case}: {row['line']!r}"
