"""The ``flocktwin`` command line. Each command is a thin parse-and-call over a library
function; the commands live in the modules of this package by subject."""

from flocktwin.cli import aas, analytics, bench, cloud, edge, hybrid, study, testbed  # noqa: F401  (they register the commands)
from flocktwin.cli._app import app

__all__ = ["app", "main"]


def main() -> None:  # pragma: no cover
    app()
