"""The ``railmpc`` command: a thin layer over :mod:`railmpc.api` (one module per group of
commands; :mod:`railmpc.cli.app` holds the Typer app and the shared helpers)."""

from railmpc.cli import campaigns, planning, reproduce, run
from railmpc.cli.app import app, sigterm_as_interrupt

__all__ = ["app", "campaigns", "main", "planning", "reproduce", "run"]


def main() -> None:
    with sigterm_as_interrupt():
        app()


if __name__ == "__main__":
    main()
