"""Issue 3: Adams local enhancement, photo files (EXIF, orientation, bad input), the batch."""

import os
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import ROOT, interrupt_cli, last_json, run_cli
from tests.synthetic.photo_files import exif_block, jpeg_with_exif
from uw_addon.io import exif
from uw_addon.enhance.options import EnhanceOptions
from uw_addon.enhance.adams import adams_enhance, clahe_continuous
from uw_addon.enhance.batch import run_enhance
from uw_addon.io.images import read_photo
from uw_addon.progress import Cancelled, Progress


def underwater_like(seed=0, size=(192, 256)):
    """A hazy green-blue scene: smooth shading, texture, a lit patch (bimodal L)."""
    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    shade = 0.35 + 0.25 * np.sin(xx / 23.0) * np.cos(yy / 31.0)
    shade[h // 4:h // 2, w // 3:2 * w // 3] += 0.3
    texture = cv2.GaussianBlur(rng.normal(0, 0.08, (h, w)).astype(np.float32), (0, 0), 1.5)
    grey = np.clip(shade + texture, 0, 1)
    bgr = np.dstack([grey * 0.95 + 0.05, grey * 0.85 + 0.08, grey * 0.35])  # blue-green cast
    return np.clip(bgr * 255, 0, 255).astype(np.uint8)


def unsaturated(bgr):
    return (bgr.min(axis=2) > 0) & (bgr.max(axis=2) < 255)


def lab8(bgr):
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB).astype(np.float32)


# --- the algorithm against OpenCV called directly ---------------------------------------

@pytest.mark.parametrize("tile,clip", [(16, 1.0), (8, 2.0)])
def test_clahe_on_L_equals_opencv_clahe(tile, clip):
    image = underwater_like(1)
    reference = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile)).apply(
        cv2.cvtColor(image, cv2.COLOR_BGR2LAB)[:, :, 0])
    steps = adams_enhance(image, EnhanceOptions(tile=tile, clip_limit=clip, strength=0.0))
    assert np.array_equal(steps.l_after, reference)
    # The written photo is 8-bit BGR: its L differs from the reference only by the
    # LAB -> BGR -> LAB rounding, except where sRGB clips (a brighter L with the same
    # strong cast leaves the gamut).
    out = steps.image
    inside_gamut = unsaturated(out)
    assert inside_gamut.mean() > 0.9
    diff = np.abs(lab8(out)[:, :, 0] - reference)
    assert diff[inside_gamut].max() <= 1 and diff.mean() < 0.5
    # ...and not by chance: an unenhanced L is far from it.
    assert np.abs(lab8(image)[:, :, 0] - reference).mean() > 5


@pytest.mark.parametrize("shape", [(192, 256), (190, 251), (192, 251), (97, 256)])
def test_continuous_clahe_equals_opencv_on_integer_input(shape):
    # The 16-bit path's own CLAHE, against OpenCV's 8-bit CLAHE on the same values
    # (including sizes that are not multiples of the tile grid: OpenCV pads).
    l = cv2.cvtColor(underwater_like(2)[:shape[0], :shape[1]], cv2.COLOR_BGR2LAB)[:, :, 0]
    for tile, clip in ((16, 1.0), (8, 2.0), (5, 3.0)):
        reference = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile)).apply(l)
        mine = clahe_continuous(l.astype(np.float32), tile, clip)
        assert np.abs(np.rint(mine) - reference).max() <= 1, (tile, clip)


def test_a_and_b_untouched_by_the_clahe_step():
    image = underwater_like(3)
    out = adams_enhance(image, EnhanceOptions(strength=0.0)).image
    before, after = lab8(image), lab8(out)
    assert np.abs(after[:, :, 0] - before[:, :, 0]).mean() > 5  # L did change
    inside_gamut = unsaturated(out)
    for channel in (1, 2):  # a and b: only the 8-bit round trip's rounding, inside the sRGB gamut
        diff = np.abs(after[:, :, channel] - before[:, :, channel])
        assert diff[inside_gamut].max() <= 1 and diff.mean() < 0.3


def reference_mask(image, tile=16, clip=1.0, side="bright"):
    l = cv2.cvtColor(image, cv2.COLOR_BGR2LAB)[:, :, 0]
    l2 = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tile, tile)).apply(l)
    _, mask = cv2.threshold(l2, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return mask > 0 if side == "bright" else mask == 0


@pytest.mark.parametrize("side", ["bright", "dark"])
def test_mask_means_of_a_and_b_are_neutral(side):
    image = underwater_like(4)
    mask = reference_mask(image, side=side)
    before = lab8(image)
    assert abs(before[:, :, 1][mask].mean() - 128) > 5  # there is a cast to remove
    out = adams_enhance(image, EnhanceOptions(mask_side=side)).image
    after = lab8(out)
    for channel in (1, 2):
        assert abs(after[:, :, channel][mask].mean() - 128) < 1.0


def test_without_mask_the_whole_picture_is_neutral_and_strength_scales():
    image = underwater_like(5)
    after = lab8(adams_enhance(image, EnhanceOptions(use_mask=False)).image)
    assert abs(after[:, :, 1].mean() - 128) < 1 and abs(after[:, :, 2].mean() - 128) < 1
    cast = lab8(image)[:, :, 2].mean() - 128
    half = lab8(adams_enhance(image, EnhanceOptions(use_mask=False, strength=0.5)).image)
    assert abs((half[:, :, 2].mean() - 128) - cast / 2) < 1.5


def test_16bit_stays_16bit_and_follows_the_8bit_result():
    image = underwater_like(6)
    deep = image.astype(np.uint16) * 257 + np.uint16(100)  # sub-8-bit detail
    out = adams_enhance(deep).image
    assert out.dtype == np.uint16
    assert len(np.unique(out[:, :, 1])) > 512  # not quantised to 256 levels
    lab = cv2.cvtColor(out.astype(np.float32) / 65535, cv2.COLOR_BGR2LAB)
    mask = reference_mask(image)
    # Inside the (8-bit reference) mask the float a/b means are near neutral; the
    # masks of the two paths agree except at the threshold's edge.
    assert abs(lab[:, :, 1][mask].mean()) < 1.5 and abs(lab[:, :, 2][mask].mean()) < 1.5
    eight = adams_enhance(image).image
    assert np.abs(out / 257.0 - eight).mean() < 2.0


@pytest.mark.parametrize("strip_pixels", [1, 1000, 1 << 18])
@pytest.mark.parametrize("use_mask", [True, False])
def test_strips_give_the_whole_image_result(monkeypatch, strip_pixels, use_mask):
    """The 8-bit path works strip by strip; it equals the plain whole-image OpenCV calls."""
    from uw_addon.enhance import adams
    monkeypatch.setattr(adams, "STRIP_PIXELS", strip_pixels)
    image = underwater_like(14, (101, 67))  # rows not a multiple of any strip height
    options = EnhanceOptions(tile=4, clip_limit=2.0, use_mask=use_mask, strength=0.7)
    lab = cv2.cvtColor(image, cv2.COLOR_BGR2LAB)
    l, a, b = cv2.split(lab)
    l2 = cv2.createCLAHE(clipLimit=2.0, tileGridSize=(4, 4)).apply(l)
    mask = cv2.threshold(l2, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)[1] if use_mask else None
    mean = cv2.mean(lab, mask)
    ramp = np.arange(256, dtype=np.float32)
    a2 = cv2.LUT(a, np.clip(np.rint(ramp + 0.7 * (128 - mean[1])), 0, 255).astype(np.uint8))
    b2 = cv2.LUT(b, np.clip(np.rint(ramp + 0.7 * (128 - mean[2])), 0, 255).astype(np.uint8))
    expected = cv2.cvtColor(cv2.merge([l2, a2, b2]), cv2.COLOR_LAB2BGR)
    assert np.array_equal(adams_enhance(image, options).image, expected)
    bgra = np.dstack([image, np.full(image.shape[:2], 7, np.uint8)])
    assert np.array_equal(adams_enhance(bgra, options).image[:, :, :3], expected)


def test_grey_is_clahe_only_and_rgba_keeps_its_alpha():
    grey = cv2.cvtColor(underwater_like(7), cv2.COLOR_BGR2GRAY)
    reference = cv2.createCLAHE(clipLimit=1.0, tileGridSize=(16, 16)).apply(grey)
    assert np.array_equal(adams_enhance(grey).image, reference)
    bgra = np.dstack([underwater_like(8), np.random.default_rng(0).integers(0, 256, (192, 256), np.uint8)])
    out = adams_enhance(bgra).image
    assert out.shape == bgra.shape and np.array_equal(out[:, :, 3], bgra[:, :, 3])
    assert np.array_equal(out[:, :, :3], adams_enhance(bgra[:, :, :3].copy()).image)


# --- EXIF and orientation ---------------------------------------------------------------

@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientation_is_applied_as_opencv_does(orientation):
    stored = underwater_like(9, (48, 64))
    data = jpeg_with_exif(stored, exif_block(orientation))
    upright_by_opencv = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    mine = exif.apply_orientation(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), orientation)
    assert mine.shape == upright_by_opencv.shape
    assert np.array_equal(mine, upright_by_opencv)


def test_exif_survives_and_no_photo_is_rotated_twice(tmp_path):
    import uw_addon.deps as deps
    pycolmap = deps.pycolmap()
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    stored = underwater_like(10)  # stored 192x256, Orientation 6: upright is 256x192 (portrait)
    (src / "turned.jpg").write_bytes(jpeg_with_exif(stored, exif_block(6, size=(256, 192))))
    (src / "plain.jpg").write_bytes(jpeg_with_exif(stored, exif_block(1)))
    png = b"".join(exif.png_parts(cv2.imencode(".png", stored)[1].tobytes(), exif_block(8, size=(256, 192))))
    (src / "turned.png").write_bytes(png)
    result = run_enhance([src], out, EnhanceOptions())
    assert not result.failed and len(result.processed) == 3
    for name, upright_shape in (("turned.jpg", (256, 192)), ("plain.jpg", (192, 256)), ("turned.png", (256, 192))):
        data = (out / name).read_bytes()
        as_stored = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        as_shown = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # applies EXIF orientation
        assert as_stored.shape[:2] == upright_shape and as_shown.shape[:2] == upright_shape, name
        block = exif.from_file_bytes(data)
        tags = exif.read_tags(block)
        assert tags["orientation"] == 1
        assert (tags["make"], tags["model"]) == ("UWCam", "Diver 3000")
        assert tags["focal_length"] == pytest.approx(24.5)
        assert (tags["pixel_x"], tags["pixel_y"]) == (upright_shape[1], upright_shape[0])
    # COLMAP, reading the files itself, finds the same camera prior in the original and the output.
    original = pycolmap.infer_camera_from_image(str(src / "plain.jpg"))
    enhanced = pycolmap.infer_camera_from_image(str(out / "plain.jpg"))
    assert enhanced.has_prior_focal_length and original.has_prior_focal_length
    assert enhanced.params[0] == pytest.approx(original.params[0])
    # from FocalLengthIn35mmFilm, by the 35 mm frame diagonal
    assert enhanced.params[0] == pytest.approx(35 * np.hypot(256, 192) / np.hypot(36, 24), rel=1e-3)


def test_stray_bytes_between_jpeg_segments_are_read_as_libjpeg_does(tmp_path):
    from uw_addon.io.images import ImageError, image_size, read_image
    pool = sorted((ROOT / "samples" / "pool" / "images").glob("*.jpg"))
    data = pool[0].read_bytes()
    assert data[2:4] == b"\xff\xe0"  # a real camera JPEG: SOI, then a JFIF APP0
    app0_end = 4 + int.from_bytes(data[4:6], "big")
    block = exif_block(6, size=(800, 450))
    app1 = b"\xff\xe1" + struct.pack(">H", len(block) + 8) + b"Exif\0\0" + block
    files = {"two-zeros.jpg": data[:app0_end] + b"\0\0" + data[app0_end:],
             # junk and a stuffed FF 00 before an EXIF APP1 (libjpeg skips both)
             "before-exif.jpg": data[:app0_end] + b"\x12\x34\xff\x00" + app1 + data[app0_end:]}
    for name, content in files.items():
        path = tmp_path / name
        path.write_bytes(content)
        # The reference: OpenCV decodes it (libjpeg only warns "extraneous bytes").
        reference = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert reference is not None and reference.shape == (450, 800, 3), name
        assert np.array_equal(read_image(path), reference), name
        assert image_size(path) == (reference.shape[1], reference.shape[0]), name
    # The EXIF after the stray bytes is found: turned as OpenCV turns it, tags kept.
    photo = read_photo(tmp_path / "before-exif.jpg")
    upright = cv2.imread(str(tmp_path / "before-exif.jpg"))
    assert upright.shape == (800, 450, 3) and np.array_equal(photo.image, upright)
    assert exif.read_tags(photo.exif)["make"] == "UWCam"
    # Still refused by name: cut-off scan data, a missing end-of-image marker.
    stray = files["two-zeros.jpg"]
    for name, content in (("half.jpg", stray[:len(stray) // 2]), ("no-eoi.jpg", stray[:-2])):
        (tmp_path / name).write_bytes(content)
        for read in (read_image, image_size):
            with pytest.raises(ImageError, match=f"{name}: truncated JPEG"):
                read(tmp_path / name)
    result = run_enhance([tmp_path / "two-zeros.jpg"], tmp_path / "out", EnhanceOptions())
    assert not result.failed and [p.name for p in result.processed] == ["two-zeros.jpg"]


# --- EXIF in TIFF output ----------------------------------------------------------------

def tiff_ifd0(data: bytes) -> list:
    """(tag, type, count) of a TIFF file's IFD0, parsed here (independent of uw_addon.exif)."""
    o = "<" if data[:2] == b"II" else ">"
    at = struct.unpack(o + "I", data[4:8])[0]
    n = struct.unpack(o + "H", data[at:at + 2])[0]
    return [struct.unpack(o + "HHI", data[at + 2 + 12 * i:at + 10 + 12 * i]) for i in range(n)]


def with_orientation(data: bytes, value: int) -> bytes:
    """``data`` (a TIFF file) with the SHORT value of its IFD0 Orientation entry set to ``value``."""
    o = "<" if data[:2] == b"II" else ">"
    at = struct.unpack(o + "I", data[4:8])[0]
    for i, (tag, kind, count) in enumerate(tiff_ifd0(data)):
        if tag == 0x0112:
            pos = at + 2 + 12 * i + 8
            return data[:pos] + struct.pack(o + "H", value) + data[pos + 2:]
    raise AssertionError("no Orientation entry")


def big_endian_tiff(image: np.ndarray) -> bytes:
    """An uncompressed big-endian RGB TIFF (one strip) built by hand: OpenCV writes only
    little-endian files, this is the other byte order on the target side."""
    h, w = image.shape[:2]
    depth = image.dtype.itemsize
    pixels = np.ascontiguousarray(image[:, :, ::-1]).astype(">u2" if depth == 2 else np.uint8).tobytes()
    entries = [(256, 3, 1, struct.pack(">HH", w, 0)), (257, 3, 1, struct.pack(">HH", h, 0)),
               (258, 3, 3, None), (259, 3, 1, struct.pack(">HH", 1, 0)), (262, 3, 1, struct.pack(">HH", 2, 0)),
               (273, 4, 1, None), (277, 3, 1, struct.pack(">HH", 3, 0)), (278, 3, 1, struct.pack(">HH", h, 0)),
               (279, 4, 1, struct.pack(">I", len(pixels))), (284, 3, 1, struct.pack(">HH", 1, 0))]
    ifd_at = 8
    bits_at = ifd_at + 2 + 12 * len(entries) + 4
    strip_at = bits_at + 6 + 2
    out = b"MM\0*" + struct.pack(">I", ifd_at) + struct.pack(">H", len(entries))
    for tag, kind, count, value in entries:
        if tag == 258:
            value = struct.pack(">I", bits_at)
        elif tag == 273:
            value = struct.pack(">I", strip_at)
        out += struct.pack(">HHI", tag, kind, count) + value
    out += b"\0\0\0\0" + struct.pack(">HHH", *([8 * depth] * 3)) + b"\0\0"
    return out + pixels


@pytest.mark.parametrize("depth", [8, 16])
@pytest.mark.parametrize("source_order", ["<", ">"])
@pytest.mark.parametrize("target", ["opencv", "big-endian"])
def test_tiff_output_keeps_exif_and_its_pixels(tmp_path, depth, source_order, target):
    import uw_addon.deps as deps
    from uw_addon.io.images import write_photo
    pycolmap = deps.pycolmap()
    image = underwater_like(30)
    if depth == 16:
        image = image.astype(np.uint16) * 257 + 3
    block = exif_block(1, size=(256, 192), order=source_order)
    jpeg = tmp_path / "original.jpg"  # the same EXIF in a JPEG, the reference
    jpeg.write_bytes(jpeg_with_exif(underwater_like(30), block))
    tif = tmp_path / "enhanced.tif"
    if target == "opencv":
        write_photo(tif, image, block)
        plain = cv2.imencode(".tif", image)[1].tobytes()
    else:
        plain = big_endian_tiff(image)
        tif.write_bytes(b"".join(exif.tiff_parts(plain, block)))
    data = tif.read_bytes()
    decoded = cv2.imread(str(tif), cv2.IMREAD_UNCHANGED)
    assert decoded.dtype == image.dtype and np.array_equal(decoded, image)
    assert np.array_equal(decoded, cv2.imdecode(np.frombuffer(plain, np.uint8), cv2.IMREAD_UNCHANGED))
    assert data[8:len(plain)] == plain[8:]  # pixels and the encoder's IFD0 untouched, all else appended
    tags = [t[0] for t in tiff_ifd0(data)]
    assert tags == sorted(tags) and {0x010F, 0x0110, 0x0112, 0x8769} <= set(tags)
    assert {t[0] for t in tiff_ifd0(plain)} <= set(tags)  # the encoder's own tags are all kept
    read = exif.read_tags(exif.from_file_bytes(data))
    assert (read["make"], read["model"], read["orientation"]) == ("UWCam", "Diver 3000", 1)
    assert read["focal_length"] == pytest.approx(24.5)
    # COLMAP reads the TIFF itself: the same focal prior as from the original's EXIF.
    original = pycolmap.infer_camera_from_image(str(jpeg))
    enhanced = pycolmap.infer_camera_from_image(str(tif))
    assert original.has_prior_focal_length and enhanced.has_prior_focal_length
    assert enhanced.params[0] == pytest.approx(original.params[0])
    assert enhanced.params[0] == pytest.approx(35 * np.hypot(256, 192) / np.hypot(36, 24), rel=1e-3)


@pytest.mark.parametrize("orientation", range(1, 9))
@pytest.mark.parametrize("depth", [8, 16])
def test_tiff_orientation_is_applied_once(tmp_path, orientation, depth):
    stored = underwater_like(32, (48, 64))
    if depth == 16:
        stored = stored.astype(np.uint16) * 257
    path = tmp_path / "photo.tif"
    path.write_bytes(with_orientation(b"".join(exif.tiff_parts(cv2.imencode(".tif", stored)[1].tobytes(), exif_block(1))),
                                      orientation))
    photo = read_photo(path)
    assert np.array_equal(photo.image, exif.apply_orientation(stored, orientation))
    assert exif.read_tags(photo.exif)["orientation"] == 1


def test_a_tiff_batch_keeps_the_tiffs_exif_and_turns_it_upright(tmp_path):
    import uw_addon.deps as deps
    pycolmap = deps.pycolmap()
    src, out = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    stored = underwater_like(31)  # stored 192x256, Orientation 6 in the TIFF's IFD0
    plain = cv2.imencode(".tif", stored)[1].tobytes()
    (src / "turned.tif").write_bytes(with_orientation(b"".join(exif.tiff_parts(plain, exif_block(1, size=(256, 192), order=">"))), 6))
    (src / "deep.tif").write_bytes(b"".join(exif.tiff_parts(cv2.imencode(".tif", stored.astype(np.uint16) * 257)[1].tobytes(),
                                                  exif_block(1))))
    (src / "bare.tif").write_bytes(plain)
    result = run_enhance([src], out, EnhanceOptions())
    assert not result.failed and len(result.processed) == 3
    notes = {(Path(n["file"]).name, n["note"]) for n in result.notes}
    assert notes == {("bare.tif", "the source had no EXIF")}  # and no "TIFF keeps no EXIF"
    for name, shape, dtype in (("turned.tif", (256, 192), np.uint8), ("deep.tif", (192, 256), np.uint16)):
        data = (out / name).read_bytes()
        decoded = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED)
        assert decoded.shape[:2] == shape and decoded.dtype == dtype
        tags = exif.read_tags(exif.from_file_bytes(data))
        assert tags["orientation"] == 1 and (tags["make"], tags["model"]) == ("UWCam", "Diver 3000")
        assert (tags["pixel_x"], tags["pixel_y"]) == (shape[1], shape[0])
        original = pycolmap.infer_camera_from_image(str(src / name))
        enhanced = pycolmap.infer_camera_from_image(str(out / name))
        assert enhanced.has_prior_focal_length and enhanced.params[0] == pytest.approx(original.params[0])
    assert exif.from_file_bytes((out / "bare.tif").read_bytes()) is None


# --- files, bad input, the batch --------------------------------------------------------

def bad_and_odd_inputs(folder: Path):
    folder.mkdir()
    good = underwater_like(11)
    cv2.imwrite(str(folder / "good.jpg"), good)
    (folder / "zero.jpg").write_bytes(b"")
    full = (folder / "good.jpg").read_bytes()
    (folder / "truncated.jpg").write_bytes(full[: len(full) // 2])
    (folder / "text.jpg").write_text("this is not a photo\n")
    (folder / "gone.jpg").symlink_to(folder / "does-not-exist.jpg")  # unreadable: dangling link
    cv2.imwrite(str(folder / "deep16.tif"), good.astype(np.uint16) * 257)
    cv2.imwrite(str(folder / "grey.png"), cv2.cvtColor(good, cv2.COLOR_BGR2GRAY))
    cv2.imwrite(str(folder / "rgba.png"), np.dstack([good, np.full(good.shape[:2], 99, np.uint8)]))
    (folder / "épave à Brest.jpg").write_bytes(full)
    if os.geteuid() != 0:  # root reads anything: this case only means something for users
        (folder / "locked.jpg").write_bytes(full)
        os.chmod(folder / "locked.jpg", 0)
    os.mkfifo(folder / "pipe.jpg")  # unreadable for root too: a read would block for ever
    return good


def test_bad_input_is_reported_by_name_and_the_batch_goes_on(tmp_path):
    good = bad_and_odd_inputs(tmp_path / "in")
    out = tmp_path / "out"
    run = run_cli("enhance", tmp_path / "in", "--out", out, "--json", "--jobs", "2", "--quiet")
    assert run.returncode == 1, run.stderr  # something failed
    result = last_json(run.stdout)
    errors = {Path(item["file"]).name: item["error"] for item in result["failed"]}
    expected = {"zero.jpg": "empty", "truncated.jpg": "truncated", "text.jpg": "not a JPEG",
                "gone.jpg": "no such file", "pipe.jpg": "not a regular file"}
    if os.geteuid() != 0:
        expected["locked.jpg"] = "permission"
    assert set(errors) == set(expected)
    for name, reason in expected.items():
        assert name in errors[name] and reason in errors[name], errors[name]
    made = {Path(p).name for p in result["processed"]}
    assert made == {"good.jpg", "deep16.tif", "grey.png", "rgba.png", "épave à Brest.jpg"}
    assert cv2.imread(str(out / "deep16.tif"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    assert cv2.imread(str(out / "grey.png"), cv2.IMREAD_UNCHANGED).ndim == 2
    rgba = cv2.imread(str(out / "rgba.png"), cv2.IMREAD_UNCHANGED)
    assert rgba.shape[2] == 4 and (rgba[:, :, 3] == 99).all()
    assert read_photo(out / "épave à Brest.jpg").image.shape == good.shape
    assert sorted(p.name for p in out.iterdir()) == sorted(made)  # nothing else, no partial files
    assert {"file", "error"} <= set(result["failed"][0]) and "seconds" in result


@pytest.mark.parametrize("flags", [[], ["--json"], ["--json", "--quiet"]], ids=["plain", "json", "json quiet"])
def test_every_failed_photo_is_named_on_stderr_with_its_reason(tmp_path, flags):
    """Without --json the reasons were nowhere (exit 1, progress lines only): one line per
    failed photo, at every loudness."""
    bad_and_odd_inputs(tmp_path / "in")
    run = run_cli("enhance", tmp_path / "in", "--out", tmp_path / "out", *flags)
    assert run.returncode == 1, run.stderr
    lines = [line for line in run.stderr.splitlines() if line.startswith("uw_addon enhance: error: ")]
    expected = {"zero.jpg": "empty", "truncated.jpg": "truncated", "text.jpg": "not a JPEG",
                "gone.jpg": "no such file", "pipe.jpg": "not a regular file"}
    if os.geteuid() != 0:
        expected["locked.jpg"] = "permission"
    assert len(lines) == len(expected), run.stderr
    for name, reason in expected.items():
        assert [line for line in lines if name in line and reason in line], (name, run.stderr)


def test_input_folder_is_refused_unless_a_suffix_is_given(tmp_path):
    cv2.imwrite(str(tmp_path / "a.jpg"), underwater_like(12))
    run = run_cli("enhance", tmp_path, "--out", tmp_path, "--json", "--quiet")
    assert run.returncode == 1 and "suffix" in last_json(run.stdout)["error"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.jpg"]
    for _ in range(2):  # the second run makes a_enh.jpg again from a.jpg, and no a_enh_enh.jpg
        run = run_cli("enhance", tmp_path, "--out", tmp_path, "--suffix", "_enh", "--json", "--quiet")
        assert run.returncode == 0, run.stderr
        assert [Path(p).name for p in last_json(run.stdout)["processed"]] == ["a_enh.jpg"]
        assert sorted(p.name for p in tmp_path.iterdir()) == [".uw_enhanced.json", "a.jpg", "a_enh.jpg"]


def test_a_users_photo_with_an_output_name_is_not_overwritten(tmp_path):
    """Only files this tool wrote (and that are unchanged since) are taken for earlier outputs;
    anything else with an output's name is the user's photo: kept, enhanced like the others,
    and the photo whose output would replace it is skipped by name."""
    import hashlib
    digest = lambda path: hashlib.sha256(path.read_bytes()).hexdigest()  # noqa: E731
    cv2.imwrite(str(tmp_path / "x.jpg"), underwater_like(14))
    cv2.imwrite(str(tmp_path / "x_enh.jpg"), underwater_like(15))  # the user's own, made elsewhere
    cv2.imwrite(str(tmp_path / "y.jpg"), underwater_like(16))
    users = digest(tmp_path / "x_enh.jpg")
    options = EnhanceOptions(suffix="_enh")
    result = run_enhance([tmp_path], tmp_path, options)
    assert [(Path(f["file"]).name, "would overwrite" in f["error"] and "x_enh.jpg" in f["error"])
            for f in result.failed] == [("x.jpg", True)], result.failed
    assert sorted(p.name for p in result.processed) == ["x_enh_enh.jpg", "y_enh.jpg"]
    assert digest(tmp_path / "x_enh.jpg") == users
    # Our own y_enh.jpg is made again from y.jpg on a second run (no y_enh_enh.jpg) ...
    again = run_enhance([tmp_path], tmp_path, options)
    assert sorted(p.name for p in again.processed) == ["x_enh_enh.jpg", "y_enh.jpg"]
    assert [Path(f["file"]).name for f in again.failed] == ["x.jpg"]
    # ... but once the user has changed it, it is theirs: not overwritten either.
    cv2.imwrite(str(tmp_path / "y_enh.jpg"), underwater_like(17))
    edited = digest(tmp_path / "y_enh.jpg")
    third = run_enhance([tmp_path], tmp_path, options)
    assert sorted(Path(f["file"]).name for f in third.failed) == ["x.jpg", "y.jpg"]
    assert digest(tmp_path / "y_enh.jpg") == edited and digest(tmp_path / "x_enh.jpg") == users
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".uw_enhanced.json", "x.jpg", "x_enh.jpg", "x_enh_enh.jpg", "y.jpg", "y_enh.jpg", "y_enh_enh.jpg"]


def test_with_a_suffix_no_file_of_the_users_is_overwritten_even_when_not_an_input(tmp_path):
    """The user's a_enh.jpg beside a.jpg when only a.jpg is given, or a b_enh.jpg in a separate
    output folder: neither is an input, neither is ours, neither is replaced."""
    (tmp_path / "out").mkdir()
    cv2.imwrite(str(tmp_path / "a.jpg"), underwater_like(20))
    cv2.imwrite(str(tmp_path / "a_enh.jpg"), underwater_like(21))
    cv2.imwrite(str(tmp_path / "b.jpg"), underwater_like(22))
    cv2.imwrite(str(tmp_path / "out" / "b_enh.jpg"), underwater_like(23))
    kept = {p: p.read_bytes() for p in (tmp_path / "a_enh.jpg", tmp_path / "out" / "b_enh.jpg")}
    options = EnhanceOptions(suffix="_enh")
    first = run_enhance([tmp_path / "a.jpg"], tmp_path, options)
    second = run_enhance([tmp_path / "b.jpg"], tmp_path / "out", options)
    for result, name in ((first, "a.jpg"), (second, "b.jpg")):
        assert not result.processed
        assert [Path(f["file"]).name for f in result.failed] == [name]
        assert "would overwrite" in result.failed[0]["error"] and "--suffix" in result.failed[0]["error"]
    assert all(p.read_bytes() == data for p, data in kept.items())


def test_an_output_folder_inside_the_input_folder_is_not_walked(tmp_path):
    photos = tmp_path / "photos"
    (photos / "deep").mkdir(parents=True)
    for i, name in enumerate(("a.jpg", "b.png", "deep/c.jpg")):
        cv2.imwrite(str(photos / name), underwater_like(30 + i))
    out = photos / "enhanced"
    first = {}
    for run_number in (1, 2):  # the second run finds the first run's outputs inside photos/
        run = run_cli("enhance", photos, "--out", out, "--json", "--quiet")
        assert run.returncode == 0, run.stderr
        result = last_json(run.stdout)
        assert sorted(Path(p).relative_to(out).as_posix() for p in result["processed"]) == \
            ["a.jpg", "b.png", "deep/c.jpg"]
        made = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file())
        assert made == ["a.jpg", "b.png", "deep/c.jpg"], run_number  # no enhanced/enhanced/...
        outputs = {name: (out / name).read_bytes() for name in made}
        first = first or outputs
        assert outputs == first  # enhanced once, from the originals, both times


def test_two_workers_write_the_same_files_as_one(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    for i in range(4):
        cv2.imwrite(str(src / f"p{i}.png"), underwater_like(20 + i))
    one = run_enhance([src], tmp_path / "one", EnhanceOptions(jobs=1))
    two = run_enhance([src], tmp_path / "two", EnhanceOptions(jobs=2))
    assert len(one.processed) == len(two.processed) == 4
    for i in range(4):
        assert (tmp_path / "one" / f"p{i}.png").read_bytes() == (tmp_path / "two" / f"p{i}.png").read_bytes()


@pytest.mark.parametrize("jobs", [1, 2])
def test_cancel_stops_the_batch_and_leaves_no_partial_file(tmp_path, jobs):
    src = tmp_path / "in"
    src.mkdir()
    for i in range(12):
        cv2.imwrite(str(src / f"p{i:02d}.jpg"), underwater_like(i))
    seen = []

    def on_update(fraction, message):
        seen.append(fraction)
        if fraction > 0:
            progress.cancel()

    progress = Progress(on_update)
    with pytest.raises(Cancelled):
        run_enhance([src], tmp_path / "out", EnhanceOptions(jobs=jobs), progress)
    written = list((tmp_path / "out").iterdir()) if (tmp_path / "out").exists() else []
    assert 1 <= len(written) < 12
    for path in written:  # every file there is a whole, readable photo
        assert not path.name.startswith(".") and cv2.imread(str(path)) is not None
    assert max(seen) < 1.0


def test_ctrl_c_while_the_workers_start_prints_no_traceback(tmp_path):
    """Ctrl-C reaches the whole process group: pool workers still importing printed a
    KeyboardInterrupt traceback each, and the JSON line was lost. Now they ignore it,
    the parent cancels: one line, exit 130, the JSON says cancelled, only whole photos."""
    src = tmp_path / "in"
    src.mkdir()
    for i in range(12):
        cv2.imwrite(str(src / f"p{i:02d}.jpg"), underwater_like(i, size=(1080, 1920)))
    out = tmp_path / "out"
    # The parent's own first photo is done before its worker has imported OpenCV.
    run = interrupt_cli("enhance", src, "--out", out, "--jobs", "2", "--json", when="1/12", deadline=20)
    assert run.returncode == 130, run.stderr
    assert "Traceback" not in run.stderr and "KeyboardInterrupt" not in run.stderr, run.stderr
    assert [line for line in run.stderr.splitlines() if "cancelled" in line] == [
        "uw_addon enhance: cancelled; nothing half-written was left behind."]
    assert last_json(run.stdout)["cancelled"] is True
    assert run.left == []  # the workers are gone with the parent
    written = list(out.iterdir()) if out.exists() else []
    assert len(written) < 12
    for path in written:
        assert not path.name.startswith(".") and cv2.imread(str(path)) is not None


def test_preview_picture_is_a_png_with_both_images_and_the_histograms(tmp_path):
    cv2.imwrite(str(tmp_path / "a.jpg"), underwater_like(13))
    png = tmp_path / "preview.png"
    run = run_cli("enhance", "--preview", tmp_path / "a.jpg", "--preview-png", png, "--out", tmp_path / "o",
                  "--json", "--quiet")
    assert run.returncode == 0, run.stderr
    picture = cv2.imread(str(png))
    assert picture.shape[1] == 1600 and picture.shape[0] == 800 * 192 // 256 + 320
    # the yellow OTSU line and both histogram colours are drawn in the plot
    plot = picture[-320:]
    for colour in ((0, 200, 255), (200, 80, 0), (0, 0, 220)):
        assert (np.abs(plot.astype(int) - colour).sum(axis=2) < 30).sum() > 50, colour
