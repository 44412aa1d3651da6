"""No function of relato_ros is longer than 80 lines (a node's callbacks stay short)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 80


def test_no_function_of_relato_ros_over_80_lines():
    long = []
    for path in sorted((ROOT / 'relato_ros').rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_LINES:
                    long.append(f'{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines})')
    assert not long, long
    assert (ROOT / 'relato_ros' / 'node.py').is_file()  # the walk saw the package
