"""``.venv/bin/relato`` as a user runs it: no ``source tools/env.sh``, a clean environment.

Every user mistake ends in one line on stderr and a non-zero exit, never a traceback; the ROS
commands set up their environment themselves (``relato_ros.environment``).
"""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RELATO = Path(sys.executable).parent / 'relato'
CLEAN_ENV = {'HOME': str(Path.home()), 'PATH': '/usr/bin:/bin', 'LANG': 'C.UTF-8'}


def relato(*args: str, timeout: float = 120.0, **env: str) -> subprocess.CompletedProcess:
    if not RELATO.is_file():
        pytest.skip(f'{RELATO} is not installed (tools/setup.sh)')
    return subprocess.run(
        [str(RELATO), *args],
        env={**CLEAN_ENV, **env},
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def one_error_line(proc: subprocess.CompletedProcess, *words: str) -> str:
    """The process failed with exactly one line on stderr that names ``words``."""
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0, (proc.stdout, proc.stderr)
    assert 'Traceback' not in proc.stderr + proc.stdout, proc.stderr
    assert len(lines) == 1, proc.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope='module')
def overlay() -> None:
    if not (ROOT / 'install' / 'setup.bash').is_file():
        pytest.skip('no colcon overlay in install/ (tools/setup.sh)')


@pytest.fixture(scope='module')
def bag(kitti00_seq: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from relato_lab.data.kitti2bag import convert

    out = tmp_path_factory.mktemp('cli') / 'bag'
    convert(kitti00_seq, out, end=1, progress=False)
    return out


def test_unknown_command() -> None:
    one_error_line(relato('bogus'), "unknown command 'bogus'", 'replay')


def test_help_still_works() -> None:
    proc = relato('--help')
    assert proc.returncode == 0 and 'replay' in proc.stdout


def test_missing_argument() -> None:
    one_error_line(relato('replay'), 'relato replay', 'required: bag')


def test_bad_value_of_an_option(overlay, tmp_path: Path) -> None:
    one_error_line(relato('replay', str(tmp_path), '--speed', 'fast'), '--speed', 'invalid')
    one_error_line(relato('replay', str(tmp_path), '--rate', 'slow'), '--rate', 'slow')


def test_missing_bag(overlay, tmp_path: Path) -> None:
    one_error_line(relato('replay', str(tmp_path / 'nope')), 'cannot open bag', 'nope')


def test_wrong_bag(overlay, tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer

    empty = tmp_path / 'empty'
    with Writer(empty, version=8):
        pass  # a valid bag without a PointCloud2 topic
    one_error_line(relato('replay', str(empty)), 'no sensor_msgs/PointCloud2')
    not_a_bag = tmp_path / 'scan.bin'
    not_a_bag.write_bytes(b'\0' * 64)
    one_error_line(relato('replay', str(not_a_bag)), 'cannot open bag')


def test_unknown_parameter(overlay, bag: Path, tmp_path: Path) -> None:
    proc = relato('replay', str(bag), '--out', str(tmp_path / 'o'), '--param', 'pipeline.bogus:=1')
    one_error_line(proc, "unknown parameter 'pipeline.bogus'")


def test_bad_parameter_value(overlay, bag: Path, tmp_path: Path) -> None:
    out = str(tmp_path / 'o')
    proc = relato('replay', str(bag), '--out', out, '--param', 'pipeline.coarse:=bogus')
    one_error_line(proc, 'pipeline.coarse')
    proc = relato('replay', str(bag), '--out', out, '--param', 'verify.min_fitness:=high')
    one_error_line(proc, 'verify.min_fitness', 'number')
    proc = relato('replay', str(bag), '--out', out, '--param', 'pipeline.coarse=fpfh')
    one_error_line(proc, 'section.field:=value')
    proc = relato('replay', str(bag), '--out', out, '--params-file', str(tmp_path / 'no.yaml'))
    one_error_line(proc, '--params-file', 'no such file')


def test_not_set_up(tmp_path: Path, bag: Path) -> None:
    """A checkout without its colcon overlay: one line saying what to run."""
    code = (
        'import sys; from pathlib import Path; import relato_ros.environment as e; '
        'e.ROOT = Path(sys.argv[1]); from relato_lab.cli import main; '
        'bag = sys.argv[2]; sys.argv = ["relato", "replay", bag]; sys.exit(main())'
    )
    proc = subprocess.run(
        [sys.executable, '-c', code, str(tmp_path), str(bag)],
        env=CLEAN_ENV,
        capture_output=True,
        text=True,
        timeout=120,
    )
    one_error_line(proc, 'run tools/setup.sh')


def test_missing_files_of_other_commands(tmp_path: Path) -> None:
    one_error_line(relato('score', str(tmp_path / 'nope')), 'relato score', 'cannot open bag')
    proc = relato('register', str(tmp_path / 'a.bin'), str(tmp_path / 'b.bin'))
    one_error_line(proc, 'not found', 'a.bin')
    proc = relato('kitti2bag', str(tmp_path / 'nope'), str(tmp_path / 'out'))
    one_error_line(proc, 'relato kitti2bag', 'nope')


@pytest.mark.ros
@pytest.mark.slow
def test_replay_without_sourcing(overlay, bag: Path, tmp_path: Path) -> None:
    """The whole command from a clean environment: it sets up ROS itself and scores the bag."""
    proc = relato(
        'replay', str(bag), '--out', str(tmp_path / 'run'), '--param', 'pipeline.coarse:=none',
        '--no-progress', timeout=300.0, ROS_DOMAIN_ID=str(random.randint(101, 200)),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'published 2 scans, odometry for 2' in proc.stdout, proc.stdout
    assert (tmp_path / 'run' / 'score.json').is_file()
