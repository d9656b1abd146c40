"""Build the installable extension zips, one per platform, and validate them.

    python tools/build_extension.py [--platform linux-x64] [--output-dir dist]

Fetches the wheels that ``blender_manifest.toml`` lists (pinned versions) into
``wheels/`` with pip, then runs Blender's own extension tool (``blender_ext.py``,
shipped inside the bpy wheel) to validate the manifest and build
``dist/uw_photogrammetry-<version>-<platform>.zip``. Prints the zip paths.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Blender platform -> wheel platform tag fragments that belong to it.
PLATFORM_TAGS = {
    "linux-x64": ("manylinux", "linux_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx",),
}


def blender_ext_tool() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        sys.exit("build_extension: the bpy module is not installed (pip install -r requirements.txt)")
    base = Path(list(spec.submodule_search_locations)[0])
    found = sorted(glob.glob(str(base / "*" / "scripts" / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py")))
    if not found:
        sys.exit(f"build_extension: blender_ext.py not found under {base}")
    return Path(found[-1])


# Exit status when a wheel cannot be fetched: the tests skip on it, as on no network.
EXIT_NO_INDEX = 3


def wheel_platform(filename: str) -> str:
    plat = filename[:-4].split("-")[-1]
    for blender_platform, fragments in PLATFORM_TAGS.items():
        if any(fragment in plat for fragment in fragments):
            return blender_platform
    raise ValueError(f"{filename}: wheel for no platform we build")


def fetch_wheel(relative: str, platforms: set[str]) -> None:
    path = ROOT / relative
    if path.exists() or wheel_platform(path.name) not in platforms:
        return
    dist, version, _python, abi, plat = path.name[:-4].split("-")
    command = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps",
               "--only-binary=:all:", "--python-version", "3.11", "--implementation", "cp",
               "--abi", abi, "--dest", str(path.parent)]
    for tag in plat.split("."):
        command += ["--platform", tag]
    command.append(f"{dist.replace('_', '-')}=={version}")
    print(f"fetching {path.name}", file=sys.stderr)
    if subprocess.run(command).returncode != 0:
        print(f"build_extension: pip could not fetch {path.name} (is the package index reachable?)",
              file=sys.stderr)
        sys.exit(EXIT_NO_INDEX)
    if not path.exists():
        sys.exit(f"build_extension: pip did not produce {path.name}; check the pin in blender_manifest.toml")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORM_TAGS),
                        help="build only these platforms (default: all three)")
    parser.add_argument("--output-dir", default=str(ROOT / "dist"))
    args = parser.parse_args(argv)

    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    platforms = set(args.platform or manifest["platforms"])
    (ROOT / "wheels").mkdir(exist_ok=True)
    for wheel in manifest.get("wheels", []):
        fetch_wheel(wheel, platforms)

    tool = blender_ext_tool()
    subprocess.run([sys.executable, str(tool), "validate", str(ROOT)], check=True)
    output_dir = Path(args.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    source = ROOT
    if platforms != set(manifest["platforms"]):
        # The tool splits by the manifest's platforms; build from a copy of the
        # manifest that names only the ones asked for, in a scratch folder.
        source = _staged_source(manifest, platforms)
    subprocess.run([sys.executable, str(tool), "build", "--source-dir", str(source),
                    "--output-dir", str(output_dir), "--split-platforms"], check=True)
    zips = []
    for platform in sorted(platforms):
        zip_path = output_dir / f"{manifest['id']}-{manifest['version']}-{platform.replace('-', '_')}.zip"
        if not zip_path.exists():
            sys.exit(f"build_extension: expected {zip_path}, the tool did not write it")
        subprocess.run([sys.executable, str(tool), "validate", str(zip_path)], check=True)
        zips.append(str(zip_path))
    print(json.dumps({"zips": zips}))
    return 0


def _staged_source(manifest: dict, platforms: set[str]) -> Path:
    import shutil
    stage = ROOT / "build" / "extension_source"
    if stage.exists():
        shutil.rmtree(stage)
    # wheels/ may hold every platform's wheels from an earlier build: copy only those the
    # staged manifest lists (the extension tool packs any file it finds).
    listed = {Path(w).name for w in manifest.get("wheels", []) if wheel_platform(Path(w).name) in platforms}
    skip_dirs = shutil.ignore_patterns(".git", ".venv", "dist", "build", "__pycache__", "tests",
                                       "bench", "tools", "samples", ".ci", "out")

    def ignore(folder, names):
        skipped = set(skip_dirs(folder, names))
        if Path(folder) == ROOT / "wheels":
            skipped |= {n for n in names if n.endswith(".whl") and n not in listed}
        return skipped

    shutil.copytree(ROOT, stage, ignore=ignore, symlinks=False)
    text = (ROOT / "blender_manifest.toml").read_text()
    lines = []
    for line in text.splitlines():
        stripped = line.strip().strip('",')
        if stripped.startswith("./wheels/") and wheel_platform(stripped.rsplit("/", 1)[-1]) not in platforms:
            continue
        if line.startswith("platforms = "):
            line = "platforms = [" + ", ".join(f'"{p}"' for p in sorted(platforms)) + "]"
        lines.append(line)
    (stage / "blender_manifest.toml").write_text("\n".join(lines) + "\n")
    return stage


if __name__ == "__main__":
    sys.exit(main())
