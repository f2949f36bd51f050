"""The three node shells stay thin: each file at most 250 lines and no function in it over 50
lines, so that the decisions live in the ROS-free objects they call (PlantSide, ControllerSide,
TrialLifecycle), where they are unit-tested without processes."""
from __future__ import annotations

import ast
import os

import pytest

SRC = os.path.join(os.path.dirname(__file__), "..", "pam_ws", "src")
SHELLS = ("pam_plant/pam_plant/plant_node.py", "pam_reference/pam_reference/reference_node.py",
          "pam_ilc/pam_ilc/ilc_node.py")
MAX_LINES, MAX_FUNCTION_LINES = 250, 50


def functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


@pytest.mark.parametrize("path", SHELLS)
def test_a_node_shell_is_at_most_250_lines_with_no_function_over_50(path):
    text = open(os.path.join(SRC, path)).read()
    assert len(text.splitlines()) <= MAX_LINES, f"{path}: {len(text.splitlines())} lines"
    long = {f.name: f.end_lineno - f.lineno + 1 for f in functions(ast.parse(text))
            if f.end_lineno - f.lineno + 1 > MAX_FUNCTION_LINES}
    assert not long, f"{path}: functions over {MAX_FUNCTION_LINES} lines: {long}"


@pytest.mark.parametrize("path", SHELLS)
def test_a_node_shell_imports_the_contract_and_diagnostics_by_their_names(path):
    tree = ast.parse(open(os.path.join(SRC, path)).read())
    aliases = [(n.module, a.name, a.asname) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
               for a in n.names if a.asname is not None and len(a.asname) == 1]
    assert not aliases, f"{path}: one-letter module aliases {aliases}"
