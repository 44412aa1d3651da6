"""The README documents every parameter the node declares (generated from the config)."""

from pathlib import Path

from relato_core.config import RelatoConfig, flatten

README = Path(__file__).resolve().parents[1] / 'README.md'


def test_every_parameter_is_in_the_readme():
    text = README.read_text()
    missing = [name for name in flatten(RelatoConfig()) if f'`{name}`' not in text]
    assert not missing, f'README lacks {missing}: run python -m relato_ros.parameters'


def test_readme_names_the_two_commands_and_ci_runs_the_test_one():
    text = README.read_text()
    assert 'make demo' in text and 'make test' in text
    ci = (README.parent / '.ci' / 'run').read_text()
    assert 'make test' in ci
