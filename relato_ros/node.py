"""Placeholder until the node lands."""


def main(args=None):
    raise SystemExit('registration_node: not built yet')
