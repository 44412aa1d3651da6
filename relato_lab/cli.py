"""The ``relato`` command line: one sub-command per module, looked up in a registry.

Each module named in ``COMMANDS`` provides ``configure(parser)`` (adds its arguments) and
``run(args) -> int``. Modules are imported only when their command runs, so ``relato --help``
stays fast and a broken optional dependency only breaks its own command.
"""

from __future__ import annotations

import argparse
import importlib
import sys

__all__ = ['COMMANDS', 'main']

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    'synth': ('relato_lab.data.synth_cli', 'simulate a KITTI-format HDL-64E sequence'),
    'train': ('relato_lab.train', 'train the ReLaTo network'),
    'evaluate': ('relato_lab.evaluate', 'network-only RE/TE per rotation level'),
    'register': ('relato_lab.register_cli', 'register two clouds (.bin .pcd .ply .npy)'),
    'benchmark': ('relato_lab.benchmark', 'relato against peers, per rotation level'),
    'kitti2bag': ('relato_lab.data.kitti2bag', 'convert a KITTI sequence to a ROS 2 bag'),
    'replay': ('relato_ros.replay', 'replay a bag through the live node and score it'),
    'score': ('relato_lab.scoring', 'score an output bag against ground truth'),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='relato', description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name, (_module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ('-h', '--help') or argv[0] not in COMMANDS:
        parser.print_help()
        return 0 if not argv or argv[0] in ('-h', '--help') else 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    cmd_parser = argparse.ArgumentParser(prog=f'relato {name}', description=COMMANDS[name][1])
    module.configure(cmd_parser)
    args = cmd_parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == '__main__':
    sys.exit(main())
