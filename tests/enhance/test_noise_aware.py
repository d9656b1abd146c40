"""Issue 3: the noise-aware method (Aldeeb & Hellwich) against synthetic ground truth."""

import cv2
import numpy as np
import pytest

from tests.helpers import last_json, run_cli
from uw_addon.enhance import noise_aware as na

CAP = 10.0 / 255.0


def scene(h=160, w=240):
    """Ground truth in 0..1: a flat weakly-textured wall (0.5) beside a strong gradient."""
    truth = np.full((h, w), 0.5, np.float32)
    truth[:, :80] = np.linspace(0.1, 0.9, 80, dtype=np.float32)[None, :]
    return truth


FLAT = (slice(40, 120), slice(150, 225))  # far (> window/2) from the gradient and the border


@pytest.mark.parametrize("count", [4, 16])
def test_averaging_n_exposures_lowers_noise_by_one_over_sqrt_n(count):
    rng = np.random.default_rng(count)
    truth, sigma = scene(), 0.02
    exposures = [truth + rng.normal(0, sigma, truth.shape).astype(np.float32) for _ in range(count)]
    mean, variance, _ = na.average_and_noise(exposures)
    residual = (mean - truth)[FLAT].std()
    assert residual == pytest.approx(sigma / np.sqrt(count), rel=0.1)
    # and the per-pixel estimate of what remains agrees with the truth
    assert np.sqrt(variance[FLAT].mean()) == pytest.approx(sigma / np.sqrt(count), rel=0.15)


def test_fpn_calibration_recovers_scale_and_offset_and_its_removal_helps(tmp_path):
    rng = np.random.default_rng(7)
    h, w = 96, 128
    scale = (1 + rng.normal(0, 0.05, (h, w))).astype(np.float32)
    offset = rng.normal(0, 0.01, (h, w)).astype(np.float32)
    stops = []
    for k, level in enumerate((0.15, 0.3, 0.5, 0.7)):  # a uniform surface at 4 stops
        stack = []
        for i in range(8):
            v = scale * (level + rng.normal(0, 0.01, (h, w))) + offset
            path = tmp_path / f"stop{k}" / f"{i}.png"
            path.parent.mkdir(exist_ok=True)
            cv2.imwrite(str(path), np.clip(np.rint(v * 65535), 0, 65535).astype(np.uint16))
            stack.append(path)
        stops.append(stack)
    fpn = na.calibrate_fpn(stops, blur_sigma=25)
    inner = (slice(8, -8), slice(8, -8))
    assert np.corrcoef(fpn["scale"][inner].ravel(), scale[inner].ravel())[0, 1] > 0.95
    assert np.abs(fpn["scale"] - scale)[inner].mean() < 0.01
    assert np.abs(fpn["offset"] - offset)[inner].mean() < 0.005
    saved = na.load_fpn(na.save_fpn(tmp_path / "fpn.npz", fpn))
    assert np.array_equal(saved["scale"], fpn["scale"])
    # A viewpoint through the same sensor: with the FPN removed the average is closer to the truth.
    truth = np.clip(scene(h, w) * 0.8 + 0.1, 0, 1)
    shots = [scale * (truth + rng.normal(0, 0.01, (h, w))).astype(np.float32) + offset for _ in range(16)]
    raw, _, _ = na.average_and_noise(shots)
    corrected, _, _ = na.average_and_noise(shots, fpn=saved)
    assert np.abs(corrected - truth)[inner].std() < 0.5 * np.abs(raw - truth)[inner].std()


def test_tone_mapping_keeps_noise_within_its_cap_where_plain_clahe_does_not():
    rng = np.random.default_rng(3)
    truth, sigma = scene(), 0.01
    noisy = truth + rng.normal(0, sigma, truth.shape).astype(np.float32)
    variance = np.full(truth.shape, sigma ** 2, np.float32)  # the known noise
    out = np.rint(na.tone_map(noisy, variance, window=65) * 255)
    # 3 sigma of the output noise within 10/255 (+2% for the 8-bit rounding, 1/sqrt(12) levels)
    assert 3 * out[FLAT].std() <= 10 * 1.02
    assert abs(out[FLAT].mean() - 255 * (0.5 - noisy.min()) / np.ptp(noisy)) < 8  # brightness kept
    # plain CLAHE (OpenCV, the paper's parameters and the tutorial ones) amplifies the same noise past the cap
    q = np.rint((noisy - noisy.min()) / np.ptp(noisy) * 255).astype(np.uint8)
    for clip, tile in ((1.0, 16), (2.0, 8)):
        plain = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile)).apply(q)
        assert 3 * plain[FLAT].std() > 1.5 * 10, (clip, tile)
    # the cap is what does it: the same equalisation without it explodes the noise
    uncapped = np.rint(na.tone_map(noisy, variance, window=65, cap=np.inf) * 255)
    assert 3 * uncapped[FLAT].std() > 10 * 10
    # and the strong texture still uses the range (gradient stretched, order kept)
    row = out[80, 10:70]
    assert np.ptp(row) > 100 and np.all(np.diff(cv2.GaussianBlur(row[None], (0, 0), 3)[0]) >= -1)


def paper_mapping(values, gain_cap, window):
    """Eqs. (8)-(10) literally: per pixel, sort the window's samples and add up their
    output slopes below the centre sample (each sample 1/n, scaled down to the cap)."""
    half = window // 2
    padded = np.pad(values, half, mode="symmetric")  # = OpenCV's BORDER_REFLECT
    n = window * window
    out = np.zeros_like(values)
    for y in range(values.shape[0]):
        for x in range(values.shape[1]):
            samples = np.sort(padded[y:y + window, x:x + window].ravel())
            slope_in = (samples[np.minimum(np.arange(n) + 1, n - 1)] - samples[np.maximum(np.arange(n) - 1, 0)]) / 2
            gain = (1.0 / n) / np.maximum(slope_in, 1e-12)  # F_i, eq. (8)
            step = np.full(n, 1.0 / n)
            capped = gain > gain_cap
            step[capped] = (gain_cap / (n * gain))[capped]  # eq. (10): T / (n F)
            below = np.searchsorted(samples, values[y, x], "left")  # samples strictly below the centre
            equal = np.searchsorted(samples, values[y, x], "right")  # ties (the border reflects)
            out[y, x] = step[:below].sum() + 0.5 * step[below:equal].sum()  # centre mid-interval
    return out


@pytest.mark.parametrize("sigma", [0.0, 0.01])
def test_tone_mapping_follows_the_papers_sorted_sample_formulation(sigma):
    rng = np.random.default_rng(5)
    values = cv2.GaussianBlur(rng.random((24, 24)).astype(np.float32), (0, 0), 2)
    values = (values - values.min()) / np.ptp(values)
    values[6:18, 6:18] = 0.5 + rng.normal(0, 0.01, (12, 12)).astype(np.float32)  # a flat noisy patch
    variance = np.full(values.shape, sigma ** 2, np.float32)
    cap = CAP if sigma else np.inf
    window, n = 15, 225
    # Bins against exact sorting. Uncapped: fine bins. Capped: bins coarse enough that a
    # lone sample in a bin is never taken for a density above the cap (n * t / bins >= 1,
    # here 2.3; the default 65 px window and 256 bins give n * t / bins >= 1 for any
    # noise below a fifth of the range).
    bins = 128 if sigma else 2048
    ours = na.tone_map(values, variance, window=window, bins=bins, cap=cap, value_range=(0, 1), fill=False)
    gain_cap = CAP / (3 * sigma) if sigma else np.inf
    reference = paper_mapping(values, gain_cap, window)
    tolerance = (8, 1.5) if sigma else (5, 0.7)  # (max, mean) in units of one sample's share 1/n
    assert np.abs(ours - reference).max() < tolerance[0] / n
    assert np.abs(ours - reference).mean() < tolerance[1] / n
    if sigma:  # the cap bites in the patch: much less spread than plain equalisation
        plain = paper_mapping(values, np.inf, window)
        assert ours[8:16, 8:16].std() < 0.5 * plain[8:16, 8:16].std()


def write_viewpoints(src, views, exposures: int, seed: int):
    """One sub-folder per viewpoint with noisy 8-bit exposures of the same scene."""
    rng = np.random.default_rng(seed)
    for view in views:
        (src / view).mkdir(parents=True)
        for i in range(exposures):
            v = scene(64, 96) + rng.normal(0, 0.02, (64, 96))
            cv2.imwrite(str(src / view / f"shot{i}.png"), np.clip(v * 255, 0, 255).astype(np.uint8))


def test_cli_groups_exposures_per_viewpoint_and_reports_a_bad_one(tmp_path):
    src = tmp_path / "dive"
    write_viewpoints(src, ("view_a", "view_b"), 3, seed=11)
    cv2.imwrite(str(src / "view_b" / "shot9.png"), np.zeros((10, 10), np.uint8))  # wrong size
    run = run_cli("enhance", src, "--out", tmp_path / "out", "--method", "noise-aware", "--json", "--quiet")
    result = last_json(run.stdout)
    assert run.returncode == 1
    assert [p.split("/")[-1] for p in result["processed"]] == ["view_a.png"]
    assert len(result["failed"]) == 1 and "shot9.png" in result["failed"][0]["error"]
    assert "differs" in result["failed"][0]["error"]
    out = cv2.imread(str(tmp_path / "out" / "view_a.png"), cv2.IMREAD_UNCHANGED)
    assert out.dtype == np.uint8 and out.shape == (64, 96)
    # by file-name pattern: shot0..2 in one folder are one viewpoint named "shot"
    flat = tmp_path / "flat"
    flat.mkdir()
    for i in range(3):
        (flat / f"wall_{i:02d}.png").write_bytes((src / "view_a" / f"shot{i}.png").read_bytes())
    run = run_cli("enhance", flat, "--out", tmp_path / "out2", "--method", "noise-aware",
                  "--group", "pattern", "--json", "--quiet")
    assert run.returncode == 0, run.stderr
    assert [p.split("/")[-1] for p in last_json(run.stdout)["processed"]] == ["wall.png"]


def test_viewpoint_names_with_dots_are_kept_whole(tmp_path):
    """Sub-folders "site.1" and "site.2" are two viewpoints: two outputs, not one clash."""
    src = tmp_path / "dive"
    write_viewpoints(src, ("site.1", "site.2"), 2, seed=12)
    run = run_cli("enhance", src, "--out", tmp_path / "out", "--method", "noise-aware", "--json", "--quiet")
    assert run.returncode == 0, run.stderr
    assert sorted(p.split("/")[-1] for p in last_json(run.stdout)["processed"]) == ["site.1.png", "site.2.png"]


def test_two_workers_apply_the_fpn_calibration_as_one_does(tmp_path):
    """With --jobs 2 the workers load the calibration themselves (once each): same files."""
    from uw_addon.enhance.options import EnhanceOptions
    from uw_addon.enhance.batch import run_enhance
    rng = np.random.default_rng(5)
    h, w = 64, 96
    fpn = {"scale": (1 + rng.normal(0, 0.2, (h, w))).astype(np.float32),
           "offset": rng.normal(0, 0.05, (h, w)).astype(np.float32), "stops": 4, "blur_sigma": 25.0}
    fpn_file = na.save_fpn(tmp_path / "fpn.npz", fpn)
    src = tmp_path / "dive"
    for view in range(5):
        (src / f"view{view}").mkdir(parents=True)
        for i in range(2):
            v = scene(h, w) * fpn["scale"] + fpn["offset"] + rng.normal(0, 0.02, (h, w))
            cv2.imwrite(str(src / f"view{view}" / f"shot{i}.png"), np.clip(v * 255, 0, 255).astype(np.uint8))
    runs = {}
    for name, jobs, calibration in (("one", 1, str(fpn_file)), ("two", 2, str(fpn_file)), ("none", 2, None)):
        result = run_enhance([src], tmp_path / name, EnhanceOptions(method="noise-aware", jobs=jobs,
                                                                        fpn_file=calibration))
        assert len(result.processed) == 5 and not result.failed, result.failed
        runs[name] = [(tmp_path / name / f"view{v}.png").read_bytes() for v in range(5)]
    assert runs["two"] == runs["one"]
    assert all(a != b for a, b in zip(runs["none"], runs["one"]))  # the calibration did something
