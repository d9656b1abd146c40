"""The one command line: its stages, a usage error, ``__main__.py`` run as a script."""

import subprocess
import sys

from tests.helpers import ROOT, run_cli


def test_help_lists_every_stage():
    from uw_addon.cli import COMMANDS
    result = run_cli("--help")
    assert result.returncode == 0, result.stderr
    for stage, _module in COMMANDS:
        assert f"    {stage} " in result.stdout or f"    {stage}\n" in result.stdout, stage


def test_unknown_stage_is_a_usage_error():
    result = run_cli("sharpen")
    assert result.returncode == 2
    assert "invalid choice" in result.stderr


def test_main_file_runs_as_a_script_like_blender_python(tmp_path):
    # `blender -b --python uw_addon/__main__.py -- <stage>` runs the file with no package:
    # it must load uw_addon from its own folder and take the arguments after "--".
    script = ROOT / "uw_addon" / "__main__.py"
    result = subprocess.run([sys.executable, str(script), "--", "--help"], capture_output=True,
                            text=True, cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "reconstruct" in result.stdout and "recolour" in result.stdout
    result = subprocess.run([sys.executable, str(script), "--version"], capture_output=True,
                            text=True, cwd=tmp_path, timeout=120)
    assert result.returncode == 0 and "uw_addon" in result.stdout
