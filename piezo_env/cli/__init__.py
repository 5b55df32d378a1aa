"""``piezo-lab``: the command line. :mod:`.app` is the application (parser, subcommands,
:func:`main`), :mod:`.kit` the toolkit its extensions share (CliError, the output rule, the
argparse types). Importing the package or the kit does not load the application."""

from __future__ import annotations


def main(argv=None) -> int:
    """The ``piezo-lab`` console script (pyproject.toml: ``piezo_env.cli:main``)."""
    from .app import main as app_main

    return app_main(argv)
