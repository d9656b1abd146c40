"""Benchmark: Adams enhancement of 24 MP JPEGs, end to end, against the OpenCV floor.

End to end = what ``run_enhance`` does per photo: read the file, decode, EXIF
and orientation, LAB, CLAHE on L, OTSU, grey world, back to BGR, encode with the
EXIF re-inserted, atomic write. The floor = the bare OpenCV calls that work needs
(imdecode, cvtColor, split, CLAHE, threshold, mean, 2 LUTs, merge, cvtColor,
imencode, write), on whole images, timed in the same run on the same files. The
stage runs its per-pixel calls in cache-sized strips (uw_addon.enhance._adams_8bit),
so it can come in under that floor. One OpenCV thread
everywhere, so "one worker" means one core. Targets: end to end <= 1.5x the floor
with one worker; two workers >= 1.7x the one-worker throughput.

    .venv/bin/python bench/bench_enhance_speed.py [--photos 12] [--megapixels 24]

The photos are real underwater frames upscaled (INTER_CUBIC) with a little grain,
carrying a camera EXIF block. The machine is shared (2 cores): figures move from
run to run; each measurement is the best of --repeat runs.
"""

from __future__ import annotations

import argparse
import concurrent.futures as futures
import multiprocessing
import resource
import shutil
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import cv2  # noqa: E402  (before anything can load pycolmap)
import numpy as np  # noqa: E402

from uw_addon.io import exif
from uw_addon.enhance.options import EnhanceOptions
from uw_addon.enhance.batch import run_enhance

DATASETS = ROOT.parent / "shared" / "datasets"


def make_photos(folder: Path, count: int, megapixels: float) -> list:
    sources = sorted((DATASETS / "underwater" / "single").glob("*.jpg"))
    kermit = DATASETS / "bundler_kermit" / "kermit000.jpg"
    block = exif.from_jpeg(kermit.read_bytes()) if kermit.exists() else None
    width = int(round(np.sqrt(megapixels * 1e6 * 1.5)))
    height = int(round(width / 1.5))
    rng = np.random.default_rng(0)
    paths = []
    for i in range(count):
        if sources:
            small = cv2.imread(str(sources[i % len(sources)]))
        else:
            small = rng.integers(0, 255, (480, 720, 3), np.uint8)
        big = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        big = cv2.add(big, rng.integers(0, 6, big.shape, np.uint8))  # grain: photo-like entropy
        data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
        if block:
            data = b"".join(exif.jpeg_parts(data, block))
        path = folder / f"photo_{i:02d}.jpg"
        path.write_bytes(data)
        paths.append(path)
    return paths


def floor_once(paths, out: Path, tile=16, clip=1.0):
    """The bare OpenCV calls, per photo."""
    out.mkdir(exist_ok=True)
    clahe = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile))
    ramp = np.arange(256, dtype=np.float32)
    for path in paths:
        image = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
        lab = cv2.cvtColor(image, cv2.COLOR_BGR2LAB)
        l, a, b = cv2.split(lab)
        l2 = clahe.apply(l)
        _, mask = cv2.threshold(l2, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        mean = cv2.mean(lab, mask)
        a2 = cv2.LUT(a, np.clip(np.rint(ramp + 128 - mean[1]), 0, 255).astype(np.uint8))
        b2 = cv2.LUT(b, np.clip(np.rint(ramp + 128 - mean[2]), 0, 255).astype(np.uint8))
        bgr = cv2.cvtColor(cv2.merge([l2, a2, b2]), cv2.COLOR_LAB2BGR)
        data = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])[1]
        (out / path.name).write_bytes(data.tobytes())


def _floor_worker(paths, out):
    cv2.setNumThreads(1)
    floor_once(paths, out)


def floor_two(pool, paths, out: Path):
    """The floor split over 2 already-running processes: what 2 cores give right now."""
    out.mkdir(exist_ok=True)
    list(pool.map(_floor_worker, [paths[0::2], paths[1::2]], [out, out]))


def timed(function, repeat):
    best = float("inf")
    for _ in range(repeat):
        started = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - started)
    return best


def cpu_seconds() -> float:
    """CPU time (user + system) of this process and of its finished children."""
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def load_average() -> str:
    """The 1, 5 and 15 minute load averages."""
    try:
        return " / ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=12)  # 6 per worker: the spawned start amortised as in a batch
    parser.add_argument("--megapixels", type=float, default=24.0)
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(f"load average (1 / 5 / 15 min) at the start: {load_average()}")
    work = Path(tempfile.mkdtemp(prefix="uw_bench_enhance_"))
    try:
        (work / "in").mkdir()
        paths = make_photos(work / "in", args.photos, args.megapixels)
        h, w = cv2.imread(str(paths[0]), cv2.IMREAD_REDUCED_COLOR_8).shape[:2]
        print(f"{len(paths)} JPEGs of about {h * w * 64 / 1e6:.1f} MP, quality 92, with EXIF; one OpenCV thread "
              "per process; shared 2-core machine, best of", args.repeat)

        cpu = {1: float("inf"), 2: float("inf")}

        def ours(jobs):
            def run():
                shutil.rmtree(work / f"out{jobs}", ignore_errors=True)
                before = cpu_seconds()
                result = run_enhance([work / "in"], work / f"out{jobs}", EnhanceOptions(jobs=jobs, jpeg_quality=95))
                cpu[jobs] = min(cpu[jobs], cpu_seconds() - before)
                assert not result.failed, result.failed
            return run

        # Interleaved, best of each: other people's work on the machine hits all alike.
        floor = one = two = ceiling = float("inf")
        context = multiprocessing.get_context("spawn")
        with futures.ProcessPoolExecutor(max_workers=2, mp_context=context) as pool:
            list(pool.map(abs, [1, 2]))  # started and warm: the ceiling excludes process start
            for _ in range(args.repeat):
                floor = min(floor, timed(lambda: floor_once(paths, work / "floor"), 1))
                one = min(one, timed(ours(1), 1))
                two = min(two, timed(ours(2), 1))
                ceiling = min(ceiling, timed(lambda: floor_two(pool, paths, work / "floor2"), 1))
        n = len(paths)
        print(f"floor (bare OpenCV calls)   {floor / n:6.3f} s/photo")
        print(f"end to end, 1 worker        {one / n:6.3f} s/photo   ratio to floor {one / floor:5.2f}  "
              f"(target <= 1.5)")
        print(f"end to end, 2 workers       {two / n:6.3f} s/photo   throughput x{one / two:4.2f} of 1 worker "
              f"(target >= 1.7; this process and 1 spawned worker, its start included)")
        print(f"machine ceiling now: the floor in 2 warm processes, throughput x{floor / ceiling:4.2f} of the floor "
              "in 1 (a 2-worker figure cannot beat this)")
        print(f"CPU time per photo (all processes): 1 worker {cpu[1] / n:.3f} s, 2 workers {cpu[2] / n:.3f} s "
              "(equal = no parallel overhead; the wall-clock gain then needs 2 free cores)")
        print(f"load average (1 / 5 / 15 min) at the end: {load_average()} "
              "(2 cores; above 2 the 2-worker figure is not meaningful)")
        kept = exif.read_tags(exif.from_jpeg((work / "out1" / paths[0].name).read_bytes()))
        print(f"EXIF kept in the output: {kept}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
