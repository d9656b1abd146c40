"""The web .glb of a real survey: size against the 10 MB target, faces, pages,
and Blender's glTF importer reading it back with its pages.

    python bench/bench_web.py [--images DIR] [--out DIR] [-- more pipeline options]

Runs ``python -m uw_addon pipeline IMAGES --web --out OUT --json`` (the defaults, dense
on; about 10 minutes for the 20-frame pool sequence on 2 cores) on the pool sequence of
``../shared/datasets/underwater/multiview_subvo_pool`` unless told otherwise. A second
run into the same OUT resumes: only the stages whose options changed run again, so
trying web options (``-- --web-faces 100000``) costs the web stage alone. Then reads
OUT/model_web.glb: its size in MB and the ratio to the target, its faces (the web stage's
and those of the imported meshes), its pages (pixels and bytes each, and their share of
the file), and imports it with ``bpy.ops.import_scene.gltf`` in an empty scene: every
page must come back as an image with pixels, used by a material. Exit status 1 when the
file is over the target or a page did not come back.
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import cv2  # noqa: E402  (before pycolmap and bpy: uw_addon/deps.py)
import numpy as np  # noqa: E402

POOL = ROOT.parent / "shared" / "datasets" / "underwater" / "multiview_subvo_pool"
TARGET_BYTES = 10_000_000  # the target: at most 10 MB


def run_pipeline(images: Path, out: Path, extra) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    started = time.monotonic()
    # stderr passes through: the progress (a bar on a terminal) and any warning.
    result = subprocess.run([sys.executable, "-m", "uw_addon", "pipeline", str(images), "--web", "--out", str(out),
                             "--json", *extra], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
    lines = [line for line in result.stdout.splitlines() if line.startswith("{")]
    if result.returncode != 0 or not lines:
        sys.exit(f"the pipeline failed (exit status {result.returncode})")
    summary = json.loads(lines[-1])
    ran = [name for name in summary["steps"] if name not in summary.get("skipped", [])]
    print(f"pipeline: {time.monotonic() - started:.0f} s here; ran {', '.join(ran) or 'no stage'}"
          f"{'; up to date: ' + ', '.join(summary['skipped']) if summary.get('skipped') else ''}")
    return summary


def glb_parts(path: Path):
    """The glTF JSON and the binary chunk of a .glb."""
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and length == len(data), f"{path}: not a glTF 2 binary"
    json_length, kind = struct.unpack_from("<I4s", data, 12)
    assert kind == b"JSON"
    gltf = json.loads(data[20:20 + json_length])
    offset = 20 + json_length
    binary = b""
    if offset < len(data):
        bin_length, kind = struct.unpack_from("<I4s", data, offset)
        assert kind == b"BIN\x00"
        binary = data[offset + 8:offset + 8 + bin_length]
    return gltf, binary


def pages_of(gltf: dict, binary: bytes):
    """Each embedded image: (name, mime type, width, height, bytes)."""
    pages = []
    for image in gltf.get("images", []):
        view = gltf["bufferViews"][image["bufferView"]]
        start = view.get("byteOffset", 0)
        encoded = np.frombuffer(binary[start:start + view["byteLength"]], np.uint8)
        pixels = cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED)
        height, width = pixels.shape[:2] if pixels is not None else (0, 0)
        pages.append((image.get("name", "?"), image.get("mimeType", "?"), width, height, view["byteLength"]))
    return pages


def import_back(path: Path):
    """Blender's glTF importer on ``path`` in an empty scene: (triangles, images back with
    pixels, images used by a material)."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(path))
    triangles = 0
    for obj in bpy.data.objects:
        if obj.type == "MESH":
            obj.data.calc_loop_triangles()
            triangles += len(obj.data.loop_triangles)
    with_pixels = [image for image in bpy.data.images if image.size[0] > 0 and image.size[1] > 0
                   and len(image.pixels) == image.size[0] * image.size[1] * image.channels]
    used = {node.image.name for material in bpy.data.materials if material.node_tree
            for node in material.node_tree.nodes if node.type == "TEX_IMAGE" and node.image is not None}
    return triangles, with_pixels, used


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=Path, default=POOL, help="survey photos (default: the pool sequence)")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "web_pool",
                        help="the pipeline's output folder (kept: a second run resumes)")
    parser.add_argument("extra", nargs="*", help="more pipeline options, after --")
    args = parser.parse_args(argv)
    if not args.images.is_dir():
        sys.exit(f"{args.images}: no such folder (the datasets are in ../shared/datasets)")

    summary = run_pipeline(args.images, args.out, args.extra)
    web = summary["steps"]["web"]
    glb = Path(web["glb"])
    size = glb.stat().st_size
    gltf, binary = glb_parts(glb)
    pages = pages_of(gltf, binary)
    page_bytes = sum(page[4] for page in pages)
    draco = "KHR_draco_mesh_compression" in gltf.get("extensionsRequired", [])
    print(f"{glb}: {size / 1e6:.2f} MB, {size / TARGET_BYTES:.2f} x the {TARGET_BYTES / 1e6:.0f} MB target; "
          f"full model.glb {(args.out / 'model.glb').stat().st_size / 1e6:.1f} MB")
    print(f"faces: {web['faces']} of {web['faces_before']}; Draco: {draco}")
    print(f"pages: {len(pages)}, {page_bytes / 1e6:.2f} MB ({page_bytes / size:.0%} of the file); "
          f"geometry and the rest {(size - page_bytes) / 1e6:.2f} MB")
    for name, mime, width, height, length in pages:
        print(f"  {name}: {mime} {width}x{height}, {length / 1e6:.2f} MB")

    triangles, with_pixels, used = import_back(glb)
    print(f"Blender's importer: {triangles} triangles, {len(with_pixels)} of {len(pages)} pages back with pixels "
          f"({', '.join(f'{i.size[0]}x{i.size[1]}' for i in with_pixels)}), {len(used)} used by a material")
    back = len(with_pixels) == len(pages) and len(used) == len(pages) and len(pages) > 0 and triangles > 0
    within = size <= TARGET_BYTES
    print(f"{'PASS' if within and back else 'FAIL'}: {'within' if within else 'over'} the target; "
          f"{'every page came back' if back else 'pages missing on import'}")
    return 0 if within and back else 1


if __name__ == "__main__":
    sys.exit(main())
