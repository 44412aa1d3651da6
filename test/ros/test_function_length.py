"""No function of relato_core or relato_ros is longer than 80 lines (a node's callbacks and the
odometry's steps stay short enough to read in one screen)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 80


@pytest.mark.parametrize('package', ['relato_core', 'relato_ros'])
def test_no_function_over_80_lines(package: str) -> None:
    long = []
    for path in sorted((ROOT / package).rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_LINES:
                    long.append(f'{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines})')
    assert not long, long
    assert (ROOT / package / '__init__.py').is_file()  # the walk saw the package
