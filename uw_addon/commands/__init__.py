"""One module per CLI sub-command (see ``uw_addon/cli.py`` for the contract).

Also what several sub-commands check of their arguments before any work: numbers in
their range (as argparse types, so a bad value is a usage error, exit 2) and output
paths that can be written (a :class:`uw_addon.cli.CommandError` naming the option).
"""

from __future__ import annotations

import argparse

from ..cli import CommandError
from ..io import files


def number_in(kind, low=None, high=None, what: str = ""):
    """An argparse ``type``: ``kind(text)`` within ``low..high`` (either end open when None);
    ``what`` says what the number means in the refusal."""
    if low is not None and high is not None:
        span = f"{low}..{high}"
    elif low is not None:
        span = f">= {low}"
    else:
        span = f"<= {high}"

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if value != value or (low is not None and value < low) or (high is not None and value > high):
            meaning = f" ({what})" if what else ""
            raise argparse.ArgumentTypeError(f"{text} is out of range: must be {span}{meaning}")
        return value
    parse.__name__ = kind.__name__  # argparse names the type in some of its own messages
    return parse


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
