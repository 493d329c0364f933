"""Every ``haul ...`` command: arguments and output only."""

from datagen.cli.main import CliError, build_parser, main

__all__ = ["CliError", "build_parser", "main"]
