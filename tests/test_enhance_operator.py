"""Issue 3: the enhance operators in real Blender (background mode: synchronous)."""

import cv2
import numpy as np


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
