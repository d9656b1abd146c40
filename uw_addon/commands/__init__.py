"""One module per CLI sub-command (see ``uw_addon/cli.py`` for the contract).

Also what several sub-commands check of their arguments before any work: output paths that
can be written (a :class:`uw_addon.cli.CommandError` naming the option). Numbers are checked
by the option registry's argparse types (``uw_addon.options``).
"""

from __future__ import annotations

import argparse

from ..cli import CommandError
from ..io import files


def output_folder(path, option: str):
    """``path`` if it can be a folder to write into; otherwise a CommandError naming ``option``."""
    try:
        return files.check_output_folder(path)
    except files.OutputPathError as error:
        raise CommandError(f"{option} {error}") from None


def output_file(path, option: str):
    """``path`` if it can be a file to write; otherwise a CommandError naming ``option``."""
    try:
        return files.check_output_file(path)
    except files.OutputPathError as error:
        raise CommandError(f"{option} {error}") from None
