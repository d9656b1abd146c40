"""Issue 3: the enhance operators in real Blender (background mode: synchronous)."""

import re

import cv2
import numpy as np
import pytest

from tests.synthetic.photo_files import flat_field_stops
from uw_addon.enhance import noise_aware as na
from uw_addon.enhance.options import EnhanceOptions
from uw_addon.enhance.batch import run_enhance


def photo(seed):
    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur(rng.random((120, 160)).astype(np.float32), (0, 0), 2) * 255
    return np.dstack([grey * 0.9, grey * 0.8, grey * 0.3]).astype(np.uint8)


def test_enhance_operator_runs_the_batch_and_reports_failures(empty_blend, tmp_path, capfd):
    bpy = empty_blend
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    for i in range(2):
        cv2.imwrite(str(src / f"p{i}.jpg"), photo(i))
    (src / "broken.jpg").write_bytes(b"")
    s = bpy.context.scene.uw.enhance
    s.input_dir, s.output_dir, s.jobs, s.tile, s.clip_limit = str(src), str(out), 1, 8, 2.0
    capfd.readouterr()
    assert bpy.ops.uw.enhance_images() == {"FINISHED"}
    assert sorted(p.name for p in out.iterdir()) == ["p0.jpg", "p1.jpg"]
    # the failure is reported by name (Blender prints an operator's reports in background mode)
    reports = capfd.readouterr().out.splitlines()
    assert any(line.startswith("Warning: ") and "broken.jpg" in line for line in reports), reports
    assert any(line.startswith("Warning: Enhance: 2 written, 1 failed") for line in reports), reports
    # the child used the panel's parameters: 8x8 / 2.0 CLAHE on L, checked against OpenCV directly
    l_in = cv2.cvtColor(cv2.imread(str(src / "p0.jpg")), cv2.COLOR_BGR2LAB)[:, :, 0]
    l_ref = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(8, 8)).apply(l_in).astype(int)
    l_out = cv2.cvtColor(cv2.imread(str(out / "p0.jpg")), cv2.COLOR_BGR2LAB)[:, :, 0].astype(int)
    assert np.abs(l_out - l_ref).mean() < 2.5  # JPEG re-encoding on top of the 8-bit round trip


def test_enhance_operator_fails_when_no_photo_is_written(empty_blend, tmp_path):
    # A missing folder, an empty one and one of unreadable photos are all errors (an ERROR
    # report raises here) naming the folder; no output folder is made for them.
    bpy = empty_blend
    s = bpy.context.scene.uw.enhance
    out = tmp_path / "out"
    missing, empty, broken = tmp_path / "no_such_photos", tmp_path / "empty", tmp_path / "broken"
    empty.mkdir()
    broken.mkdir()
    for name in ("a.jpg", "b.jpg"):
        (broken / name).write_bytes(b"")
    s.output_dir, s.jobs = str(out), 1
    for folder, message in ((missing, f"the photos folder {missing} does not exist"),
                            (empty, f"no photos .* found in {empty}"),
                            (broken, f"no photo written from {broken} \\(2 failed\\)")):
        s.input_dir = str(folder)
        with pytest.raises(RuntimeError, match=message):
            bpy.ops.uw.enhance_images()
        assert not out.exists()
    s.input_dir = str(broken / "a.jpg")
    with pytest.raises(RuntimeError, match=re.escape(f"the photos folder {broken / 'a.jpg'} is not a folder")):
        bpy.ops.uw.enhance_images()


def test_preview_operator_writes_the_png_and_loads_it(empty_blend, tmp_path):
    bpy = empty_blend
    cv2.imwrite(str(tmp_path / "a.jpg"), photo(5))
    s = bpy.context.scene.uw.enhance
    s.preview_photo, s.output_dir = str(tmp_path / "a.jpg"), str(tmp_path / "out")
    assert bpy.ops.uw.enhance_preview() == {"FINISHED"}
    png = tmp_path / "out_previews" / "a.png"
    assert png.is_file()
    image = next(im for im in bpy.data.images if bpy.path.abspath(im.filepath) == str(png))
    assert tuple(image.size) == (1600, 600 + 320)


def exposure(truth, rng, sigma=0.02):
    return np.clip(np.rint((truth + rng.normal(0, sigma, truth.shape)) * 255), 0, 255).astype(np.uint8)


def test_enhance_operator_groups_by_the_panels_name_pattern_as_the_core_does(empty_blend, tmp_path):
    bpy = empty_blend
    s = bpy.context.scene.uw.enhance
    assert s.group_pattern == EnhanceOptions().group_pattern  # one default, the core's
    rng = np.random.default_rng(2)
    src, out = tmp_path / "flat", tmp_path / "out"
    src.mkdir()
    truth = cv2.GaussianBlur(rng.random((48, 64)).astype(np.float32), (0, 0), 3) * 0.6 + 0.2
    for name in ("siteA.1", "siteA.2", "siteA.3", "siteB.1", "siteB.2", "wall_01"):
        cv2.imwrite(str(src / f"{name}.png"), exposure(truth, rng))
    pattern = r"^(.*?)\.\d+$"
    s.input_dir, s.output_dir, s.jobs, s.window = str(src), str(out), 1, 15
    s.method, s.group, s.group_pattern = "noise-aware", "pattern", pattern
    from uw_photogrammetry.operators.enhance import enhance_argv
    argv = enhance_argv(s)
    assert argv[argv.index("--group") + 1] == "pattern"
    assert argv[argv.index("--group-pattern") + 1] == pattern
    assert bpy.ops.uw.enhance_images() == {"FINISHED"}
    files = [(path, src) for path in sorted(src.iterdir())]
    expected = {f"{key}.png" for _, key in na.group_exposures(files, "pattern", pattern)}
    assert expected == {"siteA.png", "siteB.png", "wall_01.png"}
    # the default pattern would group differently: the test sees which one was used
    default = EnhanceOptions().group_pattern
    assert expected != {f"{key}.png" for _, key in na.group_exposures(files, "pattern", default)}
    assert {p.name for p in out.iterdir() if p.suffix == ".png"} == expected
    assert cv2.imread(str(out / "siteA.png"), cv2.IMREAD_UNCHANGED).shape == truth.shape  # one band, 8-bit
    # same exposures per viewpoint as the core's batch with that pattern: the same bytes
    core = run_enhance([src], tmp_path / "core", EnhanceOptions(method="noise-aware", group="pattern",
                                                                  group_pattern=pattern, window=15))
    assert not core.failed, core.failed
    assert all((out / name).read_bytes() == (tmp_path / "core" / name).read_bytes() for name in expected)
    s.group_pattern = r"^(view\d+"
    with pytest.raises(RuntimeError, match=re.escape(repr(s.group_pattern)) + " is not a regular expression"):
        bpy.ops.uw.enhance_images()


def test_calibrate_sensor_noise_operator_writes_the_cores_calibration_and_uses_it(empty_blend, tmp_path):
    bpy = empty_blend
    stops, scale = flat_field_stops(tmp_path / "stops", np.random.default_rng(7))
    s = bpy.context.scene.uw.enhance
    s.fpn_stops_dir, s.fpn_output = str(tmp_path / "stops"), str(tmp_path / "cal" / "fpn.npz")
    assert s.fpn_file == ""
    assert bpy.ops.uw.enhance_calibrate_fpn() == {"FINISHED"}
    npz = tmp_path / "cal" / "fpn.npz"
    assert bpy.path.abspath(s.fpn_file) == str(npz)  # the panel now applies it
    saved = na.load_fpn(npz)
    reference = na.calibrate_fpn(stops)
    assert int(saved["stops"]) == 3
    assert np.array_equal(saved["scale"], reference["scale"])
    assert np.array_equal(saved["offset"], reference["offset"])
    inner = (slice(8, -8), slice(8, -8))
    assert np.corrcoef(saved["scale"][inner].ravel(), scale[inner].ravel())[0, 1] > 0.9


def test_calibrate_sensor_noise_operator_names_a_bad_stops_folder(empty_blend, tmp_path):
    bpy = empty_blend
    s = bpy.context.scene.uw.enhance
    s.fpn_output = str(tmp_path / "fpn.npz")
    missing = tmp_path / "no_such_stops"
    s.fpn_stops_dir = str(missing)
    with pytest.raises(RuntimeError, match=re.escape(str(missing))):  # an ERROR report
        bpy.ops.uw.enhance_calibrate_fpn()
    one_stop = tmp_path / "one_stop"  # a folder with a single exposure stop: the CLI refuses it
    flat_field_stops(one_stop, np.random.default_rng(1), levels=(0.5,))
    s.fpn_stops_dir = str(one_stop)
    with pytest.raises(RuntimeError, match=re.escape(str(one_stop)) + ".*2 or more exposure stops"):
        bpy.ops.uw.enhance_calibrate_fpn()
    assert not (tmp_path / "fpn.npz").exists() and s.fpn_file == ""
