"""Benchmark: four 8192x8192 8-bit textures recoloured end to end vs only reading and writing them.

End to end = what the Recolour operator does: gather the images and UVs, read,
statistics, shift, write (with backup), and Blender reloading the new files
(forced: ``image.size`` decodes the file). The floor = ``cv2.imread`` +
``cv2.imwrite`` of the same four files. Each measurement runs in a fresh child
process, so its peak memory (ru_maxrss) is its own. Target: ratio <= 3, peak <= 2 GiB,
the cast left within 0.5 of neutral (after clipping; the solve's time is the "solving" phase).

    .venv/bin/python bench/bench_recolour.py [--size 8192] [--format png|jpg] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_MAKE = """
import cv2, numpy as np, sys
size, path, k = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
rng = np.random.default_rng(k)
# Smooth colour patches with grain, blue-green cast: compresses like a photo texture, not like noise.
base = cv2.resize(rng.integers(40, 200, (size // 128, size // 128, 3), dtype=np.uint8), (size, size),
                  interpolation=cv2.INTER_CUBIC)
base = cv2.add(base, (30 + 5 * k, 20, -10, 0))
grain = rng.integers(0, 12, (size, size, 3), dtype=np.uint8)
cv2.imwrite(path, cv2.add(base, grain))
"""

_FLOOR = """
import cv2, json, resource, sys, time
paths = sys.argv[1:]
cpu = time.process_time()
t = time.perf_counter()
for p in paths:
    image = cv2.imread(p, cv2.IMREAD_UNCHANGED)
    name = p.rsplit('.', 1)
    cv2.imwrite(name[0] + '.floor.' + name[1], image)
    del image
seconds = time.perf_counter() - t
print(json.dumps({"seconds": seconds, "cpu": time.process_time() - cpu,
                  "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""

_END_TO_END = """
import json, resource, sys, time
import cv2, bpy
from tests.synthetic.recolour_scene import textured_object
from uw_addon.blender.textures import recolour_objects
from uw_addon.progress import Progress
from uw_addon.recolour import RecolourOptions
paths = sys.argv[1:]
phases, last = {}, [None, 0.0]
def phase(fraction, message):  # wall time per kind of step ("measuring", "recolouring", ...)
    now = time.perf_counter()
    if last[0] is not None:
        phases[last[0]] = phases.get(last[0], 0.0) + now - last[1]
    last[:] = [message.split(" ")[0], now]
bpy.ops.wm.read_homefile(use_empty=True)
images = [bpy.data.images.load(p) for p in paths]
obj = textured_object(bpy, "Bench", images)
baseline = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
cpu = time.process_time()
t = time.perf_counter()
last[:] = ["gather", t]
result, _ = recolour_objects([obj], RecolourOptions(), Progress(phase))
phase(1.0, "blender-reload")
sizes = [tuple(image.size) for image in images]  # forces Blender to decode the reloaded files
seconds = time.perf_counter() - t
phase(1.0, "end")
assert all(image.has_data for image in images) and len(result.written) == len(paths), result.skipped
print(json.dumps({"seconds": seconds, "cpu": time.process_time() - cpu, "phases": phases,
                  "baseline_kib": baseline,
                  "peak_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "cast_before": result.cast_before, "cast_after": result.cast_after, "shift": result.shift,
                  "residual_cast": result.residual_cast}))
"""


def _child(code: str, *args) -> dict:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
                          capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        raise SystemExit(f"child failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=8192)
    parser.add_argument("--format", choices=("png", "jpg"), default="png")
    parser.add_argument("--keep", help="folder for the textures (default: a temporary folder, removed)")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="uw_bench_recolour_") as tmp:
        folder = Path(args.keep or tmp)
        folder.mkdir(parents=True, exist_ok=True)
        paths = [folder / f"texture_{k}.{args.format}" for k in range(4)]
        for k, path in enumerate(paths):
            if not path.exists():
                subprocess.run([sys.executable, "-c", _MAKE, str(args.size), str(path), str(k)], check=True)
        load_before = os.getloadavg()[0]
        floor = _child(_FLOOR, *paths)
        run = _child(_END_TO_END, *paths)
        load_after = os.getloadavg()[0]
        for path in folder.glob("*.floor.*"):
            path.unlink()

    gib = 1 << 20
    ratio = run["seconds"] / floor["seconds"]
    cpu_ratio = run["cpu"] / floor["cpu"]
    print(f"four {args.size}x{args.size} 8-bit {args.format.upper()} textures "
          f"(1-minute load average {load_before:.2f} before, {load_after:.2f} after, {os.cpu_count()} CPUs)")
    print(f"  read+write with OpenCV (floor): {floor['seconds']:.2f} s, peak {floor['peak_kib'] / gib:.2f} GiB")
    print(f"  recolour end to end:            {run['seconds']:.2f} s, peak {run['peak_kib'] / gib:.2f} GiB "
          f"(bpy + scene before the run: {run['baseline_kib'] / gib:.2f} GiB)")
    print("  phases (wall s): " + ", ".join(f"{k} {v:.1f}" for k, v in run["phases"].items()))
    print(f"  CPU time: floor {floor['cpu']:.1f} s, recolour {run['cpu']:.1f} s, ratio {cpu_ratio:.2f}")
    print(f"  ratio {ratio:.2f} (target <= 3), peak {'within' if run['peak_kib'] <= 2 * gib else 'OVER'} 2 GiB; "
          f"cast a,b {run['cast_before'][0]:+.2f},{run['cast_before'][1]:+.2f} -> "
          f"{run['cast_after'][0]:+.2f},{run['cast_after'][1]:+.2f}; "
          f"shift {run['shift'][0]:+.2f},{run['shift'][1]:+.2f} "
          f"(minus the cast where nothing clips), residual {run['residual_cast'][0]:+.2f},"
          f"{run['residual_cast'][1]:+.2f} (target: within 0.5)")
    residual_ok = math.hypot(*run["residual_cast"]) <= 0.5
    return 0 if ratio <= 3 and run["peak_kib"] <= 2 * gib and residual_ok else 1


if __name__ == "__main__":
    sys.exit(main())
