"""What enhancement gains for reconstruction: SIFT keypoints, verified matches, UCIQE/UIQM.

Raw keypoint counts reward amplified noise (CLAHE multiplies flat-area noise by about
clip + 1), so the figure that matters
is the number of geometrically verified matches per image pair: SIFT (OpenCV),
Lowe's ratio test (0.8, FLANN k-d tree matching), then a fundamental matrix by RANSAC (``ransac_px`` pixels
at the working resolution, 0.999 confidence); the inliers are counted. Pairs are
neighbours in name order (a video or a survey strip), or all pairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..options import option
from ..deps import cv2 as _cv2
from ..io.images import IMAGE_SUFFIXES, ImageError, read_photo
from ..progress import null_progress
from . import quality


@dataclass
class EvalOptions:
    pairs: str = option("neighbours", "which image pairs to match: neighbours in name order, all, or none",
                        choices=("neighbours", "all", "none"))
    max_size: int = option(1600, "long side SIFT runs at, both sets alike", low=64, unit="px")
    ransac_px: float = option(4.0, "RANSAC threshold of the fundamental matrix", low=0.0, unit="px")
    ratio: float = option(0.8, "Lowe's ratio test of the matches", low=0.0, high=1.0)
    quality: bool = option(True, "UCIQE and UIQM per image", off="--no-quality")


@dataclass
class Features:
    keypoints: np.ndarray  # (n, 2) float32 positions
    descriptors: np.ndarray | None


def working_image(image: np.ndarray, max_size: int) -> np.ndarray:
    """8-bit grey at most ``max_size`` on the long side (what SIFT sees)."""
    cv2 = _cv2()
    if image.dtype != np.uint8:
        top = float(np.iinfo(image.dtype).max) if image.dtype.kind in "ui" else 1.0
        image = np.clip(np.rint(image.astype(np.float32) * (255.0 / top)), 0, 255).astype(np.uint8)
    grey = image if image.ndim == 2 else cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2GRAY)
    scale = max_size / max(grey.shape)
    if scale < 1:
        grey = cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return grey


def sift_features(grey: np.ndarray) -> Features:
    cv2 = _cv2()
    keypoints, descriptors = cv2.SIFT_create().detectAndCompute(grey, None)
    points = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
    return Features(points, descriptors)


def verified_matches(a: Features, b: Features, ratio: float = 0.8, ransac_px: float = 4.0) -> int:
    """RANSAC inliers of a fundamental matrix between two images' ratio-tested SIFT matches."""
    cv2 = _cv2()
    if a.descriptors is None or b.descriptors is None or len(a.keypoints) < 8 or len(b.keypoints) < 8:
        return 0
    # FLANN k-d trees: brute force on 20k x 20k descriptors took ~10 s per pair here.
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    knn = matcher.knnMatch(a.descriptors, b.descriptors, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    if len(good) < 8:
        return 0
    pa = a.keypoints[[m.queryIdx for m in good]]
    pb = b.keypoints[[m.trainIdx for m in good]]
    _, inliers = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, ransac_px, 0.999)
    return 0 if inliers is None else int(inliers.sum())


@dataclass
class EvalResult:
    images: list = field(default_factory=list)  # per image: name, keypoints and quality, orig/enh
    pairs: list = field(default_factory=list)  # per pair: names, verified orig/enh
    failed: list = field(default_factory=list)
    totals: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"images": self.images, "pairs": self.pairs, "failed": self.failed, "totals": self.totals}


def _listing(folder: Path) -> list:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."))


def pair_up(orig_dir, enh_dir) -> tuple[list, list]:
    """[(original, enhanced)] by name: the same file name, else the same stem with any
    suffix added (``a.jpg`` -> ``a_enh.jpg``) or another extension."""
    originals, enhanced = _listing(Path(orig_dir)), _listing(Path(enh_dir))
    by_name = {p.name: p for p in enhanced}
    pairs, missing = [], []
    for original in originals:
        match = by_name.get(original.name) or next(
            (p for p in enhanced if p.stem.startswith(original.stem)), None)
        if match is None:
            missing.append({"file": str(original), "error": f"{original.name}: no enhanced counterpart in {enh_dir}"})
        else:
            pairs.append((original, match))
    return pairs, missing


def evaluate(orig_dir, enh_dir, options: EvalOptions | None = None, progress=None) -> EvalResult:
    options = options or EvalOptions()
    progress = progress or null_progress()
    matched, missing = pair_up(orig_dir, enh_dir)
    result = EvalResult(failed=missing)
    features = []  # (name, orig Features, enh Features); neighbours only keep the last one
    total = max(len(matched), 1)
    for index, (original, enhanced) in enumerate(matched):
        progress.update(index / total, f"features of {original.name}")
        row = {"name": original.name, "enhanced": enhanced.name}
        pair_features = []
        try:
            for key, path in (("orig", original), ("enh", enhanced)):
                image = read_photo(path).image
                found = sift_features(working_image(image, options.max_size))
                row[f"keypoints_{key}"] = len(found.keypoints)
                if options.quality:
                    small = _quality_image(image, options.max_size)
                    row[f"uciqe_{key}"] = round(quality.uciqe(small), 4)
                    row[f"uiqm_{key}"] = round(quality.uiqm(small), 4)
                pair_features.append(found)
        except ImageError as error:
            result.failed.append({"file": str(original), "error": str(error)})
            continue
        result.images.append(row)
        current = (original.name, *pair_features)
        partners = {"neighbours": features[-1:], "all": features}.get(options.pairs, [])
        for previous in partners:
            result.pairs.append({
                "a": previous[0], "b": current[0],
                "verified_orig": verified_matches(previous[1], current[1], options.ratio, options.ransac_px),
                "verified_enh": verified_matches(previous[2], current[2], options.ratio, options.ransac_px),
            })
        features = features + [current] if options.pairs == "all" else [current]
    result.totals = _totals(result)
    progress.update(1.0, "done")
    return result


def _quality_image(image, max_size):
    cv2 = _cv2()
    scale = max_size / max(image.shape[:2])
    return cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) if scale < 1 else image


def _totals(result: EvalResult) -> dict:
    totals = {}
    for key in ("keypoints_orig", "keypoints_enh", "uciqe_orig", "uciqe_enh", "uiqm_orig", "uiqm_enh"):
        values = [row[key] for row in result.images if key in row]
        if values:
            totals[f"mean_{key}"] = round(float(np.mean(values)), 4)
    for key in ("verified_orig", "verified_enh"):
        values = [pair[key] for pair in result.pairs]
        if values:
            totals[f"mean_{key}"] = round(float(np.mean(values)), 2)
            totals[f"min_{key}"] = int(np.min(values))
    if totals.get("mean_verified_orig"):
        totals["verified_ratio"] = round(totals["mean_verified_enh"] / totals["mean_verified_orig"], 3)
    if totals.get("mean_keypoints_orig"):
        totals["keypoint_ratio"] = round(totals["mean_keypoints_enh"] / totals["mean_keypoints_orig"], 3)
    return totals


def table(result: EvalResult) -> str:
    """The figures as plain text columns."""
    lines = [f"{'image':32} {'kp orig':>8} {'kp enh':>8} {'UCIQE o/e':>13} {'UIQM o/e':>13}"]
    for row in result.images:
        q_uciqe = f"{row.get('uciqe_orig', float('nan')):.3f}/{row.get('uciqe_enh', float('nan')):.3f}"
        q_uiqm = f"{row.get('uiqm_orig', float('nan')):.2f}/{row.get('uiqm_enh', float('nan')):.2f}"
        lines.append(f"{row['name'][:32]:32} {row['keypoints_orig']:8d} {row['keypoints_enh']:8d} "
                     f"{q_uciqe:>13} {q_uiqm:>13}")
    if result.pairs:
        lines.append("")
        lines.append(f"{'pair':48} {'verified orig':>14} {'verified enh':>13}")
        for pair in result.pairs:
            name = f"{pair['a']} - {pair['b']}"[:48]
            lines.append(f"{name:48} {pair['verified_orig']:14d} {pair['verified_enh']:13d}")
    lines.append("")
    lines.extend(f"{key}: {value}" for key, value in result.totals.items())
    for item in result.failed:
        lines.append(f"failed: {item['error']}")
    return "\n".join(lines)
