"""The ``relato`` command line: one sub-command per module, looked up in a registry.

Each module named in ``COMMANDS`` provides ``configure(parser)`` (adds its arguments) and
``run(args) -> int``. Modules are imported only when their command runs, so ``relato --help``
stays fast and a broken optional dependency only breaks its own command. The commands in
``NEEDS_ROS`` set up the ROS environment themselves (``relato_ros.environment``). A user's
mistake (a bad argument, a missing file, no set-up) ends in one line on stderr and exit code 2,
not a traceback; Ctrl-C in one line and 130.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ['COMMANDS', 'main']

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    'synth': ('relato_lab.data.synth_cli', 'simulate a KITTI-format lidar sequence'),
    'train': ('relato_lab.train', 'train the ReLaTo network'),
    'evaluate': ('relato_lab.evaluate', 'network-only RE/TE per rotation level'),
    'register': ('relato_lab.register_cli', 'register two clouds (.bin .pcd .ply .npy)'),
    'benchmark': ('relato_lab.benchmark', 'relato against peers, per rotation level'),
    'benchmark-odometry': (
        'relato_lab.odometry_benchmark',
        'the live node vs KISS-ICP and GenZ-ICP per scan rate',
    ),
    'kitti2bag': ('relato_lab.data.kitti2bag', 'convert a KITTI sequence to a ROS 2 bag'),
    'replay': ('relato_lab.replay.cli', 'replay a bag through the live node and score it'),
    'score': ('relato_lab.scoring', 'score an output bag against ground truth'),
    'map': ('relato_lab.map_cli', 'build a saved map (build) or look at one (show)'),
    'relocalise': ('relato_lab.relocalise_cli', 'where is this scan in a map (any yaw, no guess)'),
    'benchmark-relocalise': (
        'relato_lab.relocalise_benchmark',
        'relocalisation in maps vs FPFH+RANSAC, KISS-Matcher, Scan Context + ICP',
    ),
}
NEEDS_ROS = frozenset({'replay'})


class _Parser(argparse.ArgumentParser):
    """argparse, with a usage error in one line (``relato CMD: error: ... (see --help)``)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f'{self.prog}: error: {message} (see {self.prog} --help)\n')


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(prog='relato', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    from_console = argv is None  # only a process of its own may be re-executed
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ('-h', '--help'):
        parser.print_help()
        return 0
    if argv[0] not in COMMANDS:
        parser.error(f'unknown command {argv[0]!r} (one of: {", ".join(COMMANDS)})')
    name = argv[0]
    from relato_core.errors import RelatoError

    try:
        if name in NEEDS_ROS and not {'-h', '--help'} & set(argv[1:]):
            from relato_ros.environment import ensure_ros_environment

            ensure_ros_environment(reexec=from_console)
        module = importlib.import_module(COMMANDS[name][0])
        cmd_parser = _Parser(prog=f'relato {name}', description=COMMANDS[name][1])
        module.configure(cmd_parser)
        args = cmd_parser.parse_args(argv[1:])
        return int(module.run(args) or 0)
    except (RelatoError, OSError) as err:  # OSError: a missing or unreadable file
        print(f'relato {name}: error: {err}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'relato {name}: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
