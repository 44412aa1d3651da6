"""``.venv/bin/relato`` as a user runs it: no ``source tools/env.sh``, a clean environment.

Every user mistake ends in one line on stderr and a non-zero exit, never a traceback; the ROS
commands set up their environment themselves (``relato_ros.environment``).
"""

from __future__ import annotations

import random
import subprocess
import sys
from pathlib import Path

import numpy as np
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
    proc = relato('score', str(tmp_path / 'nope'))
    one_error_line(proc, 'relato score', 'cannot open bag')
    assert proc.returncode == 2
    proc = relato('register', str(tmp_path / 'a.bin'), str(tmp_path / 'b.bin'))
    one_error_line(proc, 'not found', 'a.bin')
    assert proc.returncode == 2
    proc = relato('kitti2bag', str(tmp_path / 'nope'), str(tmp_path / 'out'))
    one_error_line(proc, 'relato kitti2bag', 'nope')
    assert proc.returncode == 2


def test_every_usage_error_exits_2(tmp_path: Path) -> None:
    for args in (('bogus',), ('register',), ('register', 'a.bin'), ('replay',),
                 ('register', 'a.bin', 'b.bin', '--method', 'nope'),
                 ('synth', str(tmp_path), '--trajectory', 'nope.txt')):  # fmt: skip
        proc = relato(*args)
        assert proc.returncode == 2, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1, (args, proc.stderr)


def test_replay_of_a_folder_that_is_no_bag_says_what_is_missing(overlay, tmp_path: Path) -> None:
    (tmp_path / 'notabag').mkdir()
    proc = relato('replay', str(tmp_path / 'notabag'))
    one_error_line(proc, 'cannot open bag', 'no metadata.yaml')
    assert proc.returncode == 2 and 'starting registration_node' not in proc.stdout


# relato register in this process, then which heavy modules it had loaded when it answered
_REGISTER_IN_PROCESS = """
import sys
from relato_lab.cli import main
code = main(['register', *sys.argv[1:]])
heavy = [m for m in ('torch', 'open3d', 'small_gicp', 'numba', 'rclpy') if m in sys.modules]
print('exit', code, 'loaded', ','.join(heavy) or 'none')
sys.exit(code)
"""


def _register_in_process(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, '-W', 'default', '-c', _REGISTER_IN_PROCESS, *args],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip


def test_register_refuses_bad_inputs_in_one_line_before_loading_torch(tmp_path: Path) -> None:
    """The inputs are checked before torch, Open3D or small_gicp load (what took seconds)."""
    rng = np.random.default_rng(0)
    (tmp_path / 'random.bin').write_bytes(rng.bytes(16 * 5000))  # random bytes as float32
    (tmp_path / 'empty.pcd').write_bytes(b'')
    (tmp_path / 'odd.bin').write_bytes(b'\0' * 20)
    np.save(tmp_path / 'nan.npy', np.full((100, 3), np.nan, np.float32))
    np.save(tmp_path / 'far.npy', rng.uniform(-1e9, 1e9, (100, 3)).astype(np.float32))
    good = tmp_path / 'good.npy'
    np.save(good, rng.uniform(-20, 20, (1000, 3)).astype(np.float32))
    cases = {
        'missing.bin': 'cloud file not found',
        'random.bin': 'not a point cloud in metres',
        'empty.pcd': 'empty file',
        'odd.bin': 'not a multiple of 16',
        'nan.npy': 'is finite',
        'far.npy': 'beyond 10 km',
    }
    for name, words in cases.items():
        proc = _register_in_process(str(tmp_path / name), str(good))
        assert proc.stdout.strip() == 'exit 2 loaded none', (name, proc.stdout, proc.stderr)
        line = one_error_line(proc, 'relato register: error:', words)
        assert 'Warning' not in line, line


def test_register_on_random_bytes_from_the_console_no_warnings(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    (tmp_path / 'random.bin').write_bytes(rng.bytes(16 * 5000))
    proc = relato('register', str(tmp_path / 'random.bin'), str(tmp_path / 'random.bin'))
    one_error_line(proc, 'not a point cloud in metres')
    assert proc.returncode == 2 and proc.stdout == ''


def test_open3d_chatter_stays_off_the_terminal(tmp_path: Path) -> None:
    (tmp_path / 'garbage.pcd').write_bytes(b'this is no point cloud\n' * 20)
    proc = relato('register', str(tmp_path / 'garbage.pcd'), str(tmp_path / 'garbage.pcd'))
    line = one_error_line(proc, 'garbage.pcd', 'not a readable point cloud')
    assert '[Open3D' not in proc.stdout + line and proc.returncode == 2


_INTERRUPTED_AT_TORCH = """
import os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)  # as from a terminal
class _Interrupt:
    def find_spec(self, name, path=None, target=None):
        if name == 'torch':
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None
sys.meta_path.insert(0, _Interrupt())
from relato_lab.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_ctrl_c_during_a_command_is_one_line(tmp_path: Path) -> None:
    """A Ctrl-C while torch loads (made by an import hook, not by a timer)."""
    rng = np.random.default_rng(2)
    for name in ('a.npy', 'b.npy'):
        np.save(tmp_path / name, rng.uniform(-20, 20, (2000, 3)).astype(np.float32))
    proc = subprocess.run(
        [sys.executable, '-c', _INTERRUPTED_AT_TORCH, 'register', str(tmp_path / 'a.npy'),
         str(tmp_path / 'b.npy')],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 130, proc.stderr
    one_error_line(proc, 'relato register: interrupted')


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
