"""Issue 2: the extension registers in real Blender and installs like a user installs it."""

import json
import os
import subprocess
import sys
import textwrap
import tomllib
import zipfile

import pytest

from tests.helpers import ROOT


def test_registers_panel_operators_and_settings(extension, empty_blend):
    bpy = empty_blend
    assert hasattr(bpy.types, "UW_PT_main")
    assert bpy.types.UW_PT_main.bl_category == "Underwater"
    assert hasattr(bpy.context.scene, "uw")
    assert bpy.ops.uw.check_dependencies() == {"FINISHED"}


def test_panel_boxes_follow_pipeline_order(extension):
    from uw_photogrammetry import operators
    from uw_addon.cli import COMMANDS
    labels = [module.__name__.rsplit(".", 1)[-1] for module in operators.STAGE_MODULES]
    in_pipeline_order = [module for _name, module in COMMANDS]
    assert set(labels) <= set(in_pipeline_order), labels
    assert labels == [module for module in in_pipeline_order if module in labels]


def test_manifest_declares_what_blender_needs():
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert manifest["id"] == "uw_photogrammetry"
    assert manifest["schema_version"] == "1.0.0"
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert "files" in manifest["permissions"]
    assert set(manifest["platforms"]) == {"linux-x64", "windows-x64", "macos-arm64"}
    wheels = " ".join(manifest["wheels"])
    for name in ("pycolmap", "opencv_python_headless", "xatlas"):
        assert wheels.count(name) == 3, name
    assert "numpy" not in wheels  # Blender ships it


@pytest.fixture(scope="module")
def linux_zip(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    result = subprocess.run([sys.executable, str(ROOT / "tools" / "build_extension.py"),
                             "--platform", "linux-x64", "--output-dir", str(out)],
                            capture_output=True, text=True, timeout=1200)
    if result.returncode == 3:  # tools/build_extension.py: EXIT_NO_INDEX
        pytest.skip("the package index cannot be reached to fetch the extension's wheels: "
                    + result.stderr.strip().splitlines()[-1])
    assert result.returncode == 0, result.stdout + result.stderr
    zips = json.loads(result.stdout.strip().splitlines()[-1])["zips"]
    assert len(zips) == 1
    return zips[0]


def test_build_makes_a_validated_linux_zip(linux_zip):
    with zipfile.ZipFile(linux_zip) as archive:
        names = archive.namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert any(n.startswith("uw_addon/") for n in names)
    assert any(n.startswith("wheels/pycolmap") and "manylinux" in n for n in names)
    assert not any("win_amd64" in n or "macosx" in n for n in names)
    assert not any(n.startswith(("tests/", ".git/", ".venv/")) for n in names)


def test_install_enable_and_run_like_a_user(linux_zip, tmp_path):
    # A throwaway user folder: Blender's own install operator puts the extension in its
    # user_default repository and the bundled wheels in its .local site-packages.
    script = textwrap.dedent(f"""
        import json, sys
        import bpy, addon_utils
        result = bpy.ops.extensions.package_install_files(
            filepath={linux_zip!r}, repo="user_default", enable_on_install=True)
        enabled = "bl_ext.user_default.uw_photogrammetry" in bpy.context.preferences.addons
        ran = bpy.ops.uw.check_dependencies()
        print(json.dumps({{"install": sorted(result), "enabled": enabled, "ran": sorted(ran),
                          "panel": hasattr(bpy.types, "UW_PT_main")}}))
    """)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path))
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            env=env, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report == {"install": ["FINISHED"], "enabled": True, "ran": ["FINISHED"], "panel": True}
    installed = tmp_path / "extensions" / "user_default" / "uw_photogrammetry"
    assert (installed / "blender_manifest.toml").is_file()
    site = tmp_path / "extensions" / ".local" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
    for package in ("pycolmap", "cv2", "xatlas", "scipy"):
        assert any(site.glob(f"{package}*")), f"bundled wheel {package} was not installed"
