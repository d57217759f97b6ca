"""The mutation targets in pyproject.toml (``scripts/mutation.py``) name modules, functions and tests that exist.

A renamed test or function would otherwise surface only when someone runs the mutation script (tens of
minutes), as an error about the baseline; this keeps the list honest at every ``make test``.
"""

from __future__ import annotations

import ast
import importlib.util
import sys

from tests.conftest import ROOT

_spec = importlib.util.spec_from_file_location("tcpcal_mutation_script", ROOT / "scripts" / "mutation.py")
mutation = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = mutation  # its dataclasses look their module up
_spec.loader.exec_module(mutation)


def _test_names(path) -> set[str]:
    return {node.name for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith("test")}


def test_every_target_names_modules_functions_and_tests_that_exist():
    targets, _ = mutation.load_targets(ROOT / "pyproject.toml")
    assert targets
    for target in targets:
        module = ROOT / target.module
        assert module.is_file(), target.module
        mutation.function_lines(module.read_text(), target.functions)  # SystemExit names what is missing
        for test in target.tests:
            file, _, name = test.partition("::")
            assert (ROOT / file).is_file(), f"{target.module}: {file} does not exist"
            if name:
                assert name.split("[")[0] in _test_names(ROOT / file), f"{target.module}: {test} does not exist"
