"""Photo files without decoding: sizes from headers, truncation, data after a JPEG's end.

Sizes are checked against OpenCV decoding the same files; the photos are the real
underwater frames of ``samples/pool`` (in the repository), re-encoded in several
formats and depths.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import ROOT
from tests.synthetic.photo_files import exif_block, jpeg_with_exif
from uw_addon.io import exif
from uw_addon.enhance.options import EnhanceOptions
from uw_addon.enhance.batch import run_enhance
from uw_addon.io.images import ImageError, image_size, read_image, read_photo

POOL = ROOT / "samples" / "pool" / "images"


def pool_photo(index=0):
    return sorted(POOL.glob("*.jpg"))[index]


def variants(folder: Path) -> list:
    """The pool photos in every format and layout the reconstruction reads."""
    folder.mkdir()
    photo = cv2.imread(str(pool_photo(0)))
    odd = photo[:449, :799]  # odd sides: no even-size assumption hides a swap or a rounding
    grey = cv2.cvtColor(odd, cv2.COLOR_BGR2GRAY)
    paths = [pool_photo(1)]  # as shipped: baseline JPEG from another encoder
    jobs = [("progressive.jpg", odd, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]),
            ("restarts.jpg", odd, [cv2.IMWRITE_JPEG_RST_INTERVAL, 4]),
            ("grey.jpg", grey, []),
            ("colour.png", odd, []), ("deep.png", odd.astype(np.uint16) * 257, []), ("grey.png", grey, []),
            ("colour.tif", odd, []), ("deep.tiff", odd.astype(np.uint16) * 257, []), ("grey.tif", grey, []),
            ("packbits.tif", odd, [cv2.IMWRITE_TIFF_COMPRESSION, 32773])]
    for name, image, params in jobs:
        assert cv2.imwrite(str(folder / name), image, params)
        paths.append(folder / name)
    # Orientation 6: the stored size (what COLMAP uses) is not the upright one.
    (folder / "turned.jpg").write_bytes(jpeg_with_exif(odd, exif_block(6, size=(449, 799))))
    return paths + [folder / "turned.jpg"]


def test_header_sizes_equal_opencv_decoding(tmp_path):
    paths = variants(tmp_path / "photos")
    for path in paths:
        decoded = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        assert image_size(path) == (decoded.shape[1], decoded.shape[0]), path.name
    assert image_size(tmp_path / "photos" / "turned.jpg") == (799, 449)


def test_cut_off_empty_and_garbage_files_are_refused_by_name(tmp_path):
    good = variants(tmp_path / "photos")
    bad = tmp_path / "bad"
    bad.mkdir()
    for path in good:
        data = path.read_bytes()
        for cut in (len(data) // 2, len(data) - 2, 40):
            (bad / f"cut{cut}-{path.name}").write_bytes(data[:cut])
    (bad / "empty.jpg").write_bytes(b"")
    (bad / "text.png").write_text("not a photo\n")
    (bad / "text.tif").write_text("not a photo\n")
    (bad / "noise.jpg").write_bytes(b"\xff\xd8" + np.random.default_rng(0).bytes(5000))
    for path in sorted(bad.iterdir()):
        with pytest.raises(ImageError) as caught:
            image_size(path)
        assert str(path) in str(caught.value)
        assert any(word in str(caught.value) for word in ("truncated", "empty", "corrupt", "not a")), caught.value
    cut_before_the_end = bad / f"cut{len(good[0].read_bytes()) - 2}-{good[0].name}"
    with pytest.raises(ImageError, match="truncated JPEG"):
        image_size(cut_before_the_end)


def test_a_jpeg_with_data_after_its_end_is_read_with_its_exif(tmp_path):
    photo = cv2.imread(str(pool_photo(2)))
    plain = jpeg_with_exif(photo, exif_block(1, size=(800, 450)))
    second = cv2.imencode(".jpg", photo[::4, ::4])[1].tobytes()  # like an MPF preview after the main picture
    src = tmp_path / "in"
    src.mkdir()
    (src / "trailer.jpg").write_bytes(plain + b"\x00" * 16 + b"SONY trailer \xff\xd8\xff\x00 junk")
    (src / "mpf.jpg").write_bytes(plain + second)
    (src / "cut.jpg").write_bytes(plain[:-2] + b"\x00" * 16)  # no end-of-image marker: still truncated
    reference = cv2.imdecode(np.frombuffer(plain, np.uint8), cv2.IMREAD_UNCHANGED)
    for name in ("trailer.jpg", "mpf.jpg"):
        assert np.array_equal(read_image(src / name), reference), name
        assert image_size(src / name) == (800, 450)
        assert exif.read_tags(read_photo(src / name).exif)["make"] == "UWCam"
    with pytest.raises(ImageError, match="cut.jpg: truncated"):
        read_photo(src / "cut.jpg")

    result = run_enhance([src], tmp_path / "out", EnhanceOptions())
    assert sorted(Path(p).name for p in result.processed) == ["mpf.jpg", "trailer.jpg"]
    assert [Path(f["file"]).name for f in result.failed] == ["cut.jpg"]
    assert "truncated" in result.failed[0]["error"]
    for name in ("trailer.jpg", "mpf.jpg"):
        tags = exif.read_tags(exif.from_file_bytes((tmp_path / "out" / name).read_bytes()))
        assert (tags["make"], tags["model"]) == ("UWCam", "Diver 3000")
