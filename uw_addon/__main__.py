"""Entry point for ``python -m uw_addon`` and for a Blender binary:

    blender -b scene.blend --python <extension>/uw_addon/__main__.py -- <stage> ...

Run as a script, this file has no package; it loads ``uw_addon`` from its own
folder by file location (no ``sys.path`` edits), then runs the same CLI.
"""

import sys

if __package__ in (None, ""):
    import importlib.util
    import pathlib

    _here = pathlib.Path(__file__).resolve().parent
    if "uw_addon" not in sys.modules:
        _spec = importlib.util.spec_from_file_location(
            "uw_addon", _here / "__init__.py", submodule_search_locations=[str(_here)])
        _module = importlib.util.module_from_spec(_spec)
        sys.modules["uw_addon"] = _module
        _spec.loader.exec_module(_module)
    # The one absolute import of the package: run as a script, there is no parent package.
    from uw_addon.cli import blender_argv, exit_quietly, main

    # Inside Blender, our arguments come after "--"; as a plain script, all of them.
    _argv = blender_argv(sys.argv) if "--" in sys.argv else sys.argv[1:]
    exit_quietly(main(_argv))
else:
    from .cli import exit_quietly, main

    if __name__ == "__main__":
        exit_quietly(main())
