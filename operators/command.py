"""``blender --command uw_photogrammetry <stage> ...``: the one command line inside Blender.

Blender 4.2+ runs a command an enabled extension registered (``bpy.utils.register_cli_command``)
with every argument after its id, in background mode, and exits with the number the command
returns. This one runs ``uw_addon.cli.main`` in Blender's own process, so every stage (the
``pipeline`` with its Blender steps too) is there, as with ``python -m uw_addon``.
"""

import bpy

from ..uw_addon.cli import main

COMMAND = "uw_photogrammetry"  # the extension's id (blender_manifest.toml)
PROG = f"blender --command {COMMAND}"

_handle = None


def execute(argv) -> int:
    """Run the CLI on ``argv``; its exit status. argparse ends ``--help`` and a usage error
    with SystemExit: here its status, not the end of Blender's own shutdown."""
    try:
        return main(list(argv), prog=PROG)
    except SystemExit as end:
        return end.code if isinstance(end.code, int) else 0 if end.code is None else 1


def register():
    global _handle
    _handle = bpy.utils.register_cli_command(COMMAND, execute)


def unregister():
    global _handle
    if _handle is not None:
        bpy.utils.unregister_cli_command(_handle)
        _handle = None
