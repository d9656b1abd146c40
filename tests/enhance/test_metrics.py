"""Issue 3: UCIQE/UIQM against hand-computed values, verified matches, the eval-features CLI."""

import cv2
import numpy as np
import pytest

from tests.helpers import last_json, run_cli
from uw_addon.enhance import quality
from uw_addon.enhance.features import sift_features, verified_matches


def lab_of(bgr_pixel):
    return cv2.cvtColor(np.array([[bgr_pixel]], np.float32) / 255, cv2.COLOR_BGR2LAB)[0, 0]


def test_uciqe_terms_on_pictures_with_known_answers():
    assert quality.uciqe(np.full((32, 32, 3), 128, np.uint8)) == pytest.approx(0, abs=1e-6)
    # neutral halves at two greys: no chroma, no saturation, contrast = L difference / 100
    two = np.full((40, 40, 3), 50, np.uint8)
    two[:, 20:] = 200
    l_dark, l_bright = lab_of((50, 50, 50))[0], lab_of((200, 200, 200))[0]
    sigma_c, con_l, mu_s = quality.uciqe_terms(two)
    # (OpenCV gives neutral greys a chroma of a few hundredths of a unit)
    assert sigma_c == pytest.approx(0, abs=1e-3) and mu_s == pytest.approx(0, abs=5e-3)
    assert con_l == pytest.approx((l_bright - l_dark) / 100, abs=1e-4)
    assert quality.uciqe(two) == pytest.approx(0.4680 * sigma_c + 0.2745 * con_l + 0.2576 * mu_s, abs=1e-6)
    assert quality.uciqe(two) == pytest.approx(0.2745 * con_l, abs=2e-3)
    # one colour: chroma constant (std 0), saturation C / sqrt(C^2 + L^2)
    l, a, b = lab_of((40, 160, 30))
    sigma_c, con_l, mu_s = quality.uciqe_terms(np.full((16, 16, 3), (40, 160, 30), np.uint8))
    assert sigma_c == pytest.approx(0, abs=1e-4) and con_l == pytest.approx(0, abs=1e-4)
    assert mu_s == pytest.approx(np.hypot(a, b) / np.sqrt(a * a + b * b + l * l), rel=1e-4)


def test_uiqm_terms_on_pictures_with_known_answers():
    # UICM of a uniform colour: no variance, mean RG = R-G, YB = (R+G)/2-B
    flat = np.full((16, 16, 3), (30, 180, 90), np.uint8)  # B, G, R
    assert quality.uicm(flat) == pytest.approx(-0.0268 * np.hypot(90 - 180, (90 + 180) / 2 - 30), rel=1e-5)
    # UIConM: every 8x8 block holds 50 and 150 -> r = 0.5 -> -r ln r
    checker = np.where((np.indices((32, 32)).sum(axis=0) % 2) == 0, 50, 150).astype(np.uint8)
    grey3 = np.dstack([checker] * 3)
    assert quality.uiconm(grey3) == pytest.approx(-0.5 * np.log(0.5), rel=1e-3)
    # EME: blocks with max/min = e^2 everywhere -> 2 * 2 = 4
    channel = np.where(checker == 50, 10.0, 10.0 * np.e ** 2).astype(np.float32)
    assert quality.eme(channel) == pytest.approx(4.0, rel=1e-5)
    # flat picture: no edges, no contrast
    assert quality.uism(flat) == 0 and quality.uiconm(flat) == 0
    assert quality.uiqm(flat) == pytest.approx(0.0282 * quality.uicm(flat))


def textured(seed, size=(240, 320)):
    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random(size).astype(np.float32), (0, 0), 2.0)
    return cv2.normalize(noise, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def test_verified_matches_find_a_true_pair_and_reject_a_false_one():
    scene = textured(1, (300, 400))
    a = scene[20:260, 20:340]
    b = scene[35:275, 28:348]  # the same scene moved by (8, 15) px
    unrelated = textured(2)
    fa, fb, fu = (sift_features(x) for x in (a, b, unrelated))
    true_pair = verified_matches(fa, fb)
    false_pair = verified_matches(fa, fu)
    assert true_pair > 100
    assert false_pair < 0.1 * true_pair


def test_eval_features_cli_reports_keypoints_pairs_and_quality(tmp_path):
    orig, enh = tmp_path / "orig", tmp_path / "enh"
    orig.mkdir(), enh.mkdir()
    scene = textured(3, (300, 420))
    for i in range(3):
        view = scene[10 + 5 * i:250 + 5 * i, 10 + 20 * i:330 + 20 * i]
        cv2.imwrite(str(orig / f"v{i}.png"), cv2.cvtColor(view // 2 + 40, cv2.COLOR_GRAY2BGR))  # low contrast
        cv2.imwrite(str(enh / f"v{i}.png"), cv2.cvtColor(view, cv2.COLOR_GRAY2BGR))
    run = run_cli("eval-features", orig, enh, "--json", "--quiet")
    assert run.returncode == 0, run.stderr
    result = last_json(run.stdout)
    assert [row["name"] for row in result["images"]] == ["v0.png", "v1.png", "v2.png"]
    assert [(p["a"], p["b"]) for p in result["pairs"]] == [("v0.png", "v1.png"), ("v1.png", "v2.png")]
    for row in result["images"]:  # keypoints: what OpenCV's SIFT finds on the same file
        grey = cv2.imread(str(orig / row["name"]), cv2.IMREAD_GRAYSCALE)
        assert row["keypoints_orig"] == len(cv2.SIFT_create().detect(grey, None))
        assert {"uciqe_orig", "uciqe_enh", "uiqm_orig", "uiqm_enh"} <= set(row)
    assert all(p["verified_orig"] > 50 and p["verified_enh"] > 50 for p in result["pairs"])
    assert result["totals"]["mean_uiqm_enh"] > result["totals"]["mean_uiqm_orig"]  # more contrast
    assert "verified orig" in run.stderr  # the table (stdout carries the JSON)
