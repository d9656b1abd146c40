"""Photo files built by hand, independent of uw_addon.io: an EXIF block in either byte order,
a JPEG carrying it, flat-field stops of a sensor with fixed-pattern noise."""

import struct

import cv2
import numpy as np


def exif_block(orientation=1, make="UWCam", model="Diver 3000", focal=(245, 10), size=(256, 192), order="<",
               focal_35mm=35):
    """An EXIF block built by hand (independent of uw_addon.exif), in either byte order."""
    o = order
    entries0 = [(0x010F, 2, make.encode() + b"\0"), (0x0110, 2, model.encode() + b"\0"),
                (0x0112, 3, struct.pack(o + "HH", orientation, 0))]
    exif_entries = [(0x920A, 5, struct.pack(o + "II", *focal)), (0xA405, 3, struct.pack(o + "HH", focal_35mm, 0)),
                    (0xA002, 4, struct.pack(o + "I", size[0])), (0xA003, 4, struct.pack(o + "I", size[1])),
                    (0x9000, 7, b"0232")]
    ifd0_at = 8
    ifd0_len = 2 + 12 * (len(entries0) + 1) + 4
    exif_at = ifd0_at + ifd0_len
    exif_len = 2 + 12 * len(exif_entries) + 4
    data_at = exif_at + exif_len
    blobs = bytearray()

    def ifd(entries, extra=()):
        nonlocal blobs
        out = struct.pack(o + "H", len(entries) + len(extra))
        for tag, kind, value in list(entries) + list(extra):
            count = len(value) if kind in (2, 7) else 1
            if len(value) <= 4:
                out += struct.pack(o + "HHI", tag, kind, count) + value.ljust(4, b"\0")
            else:
                out += struct.pack(o + "HHII", tag, kind, count, data_at + len(blobs))
                blobs += value
        return out + b"\0\0\0\0"

    first = ifd(entries0, [(0x8769, 4, struct.pack(o + "I", exif_at))])
    second = ifd(exif_entries)
    magic = b"II*\0" if o == "<" else b"MM\0*"
    return magic + struct.pack(o + "I", ifd0_at) + first + second + bytes(blobs)


def jpeg_with_exif(image, block):
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    data = data.tobytes()
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(block) + 8) + b"Exif\0\0" + block + data[2:]


def flat_field_stops(folder, rng, h=48, w=64, levels=(0.2, 0.45, 0.7), per_stop=4):
    """A uniform surface through a sensor with per-pixel scale and offset, at several stops
    (16-bit PNGs, one sub-folder per stop), as in tests/enhance/test_noise_aware.py."""
    scale = (1 + rng.normal(0, 0.05, (h, w))).astype(np.float32)
    offset = rng.normal(0, 0.01, (h, w)).astype(np.float32)
    stops = []
    for k, level in enumerate(levels):
        stack = []
        for i in range(per_stop):
            v = scale * (level + rng.normal(0, 0.01, (h, w))) + offset
            path = folder / f"stop{k}" / f"{i}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), np.clip(np.rint(v * 65535), 0, 65535).astype(np.uint16))
            stack.append(path)
        stops.append(stack)
    return stops, scale
