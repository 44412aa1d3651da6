"""The ``registration_node`` executable: Ctrl-C ends it cleanly at any moment, even while the
modules load (torch, Open3D and rclpy take seconds to import before ``main`` can catch it)."""

from __future__ import annotations

__all__ = ['main']


def main(args: list[str] | None = None) -> None:
    """Imports the node and runs :func:`relato_ros.node.main`."""
    try:
        from relato_ros.node import main as run
    except KeyboardInterrupt:
        raise SystemExit(0) from None
    run(args)
