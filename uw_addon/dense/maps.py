"""COLMAP's depth and normal map ``.bin`` files and the ``stereo/*.cfg`` files.

Format (COLMAP ``src/colmap/mvs/mat.h``, ``Mat<T>::Write``): an ASCII header
``W&H&C&`` followed directly by ``W*H*C`` little-endian float32 values, stored
channel-planar: index ``c*W*H + row*W + col``. Depth maps have C=1, normal maps
C=3. Verified against pycolmap 4.2.1 (``DepthMap.write``/``NormalMap.write``
give byte-identical files; see tests/dense/test_maps.py).

We write the files ourselves instead of going through ``pycolmap.NormalMap.from_array``:
that copies an interleaved (H, W, 3) array element by element into COLMAP's planar
storage, so the normals come out scrambled and fusion of correct maps keeps almost
nothing (its normal check fails). Every write is atomic (temp file, ``os.replace``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.files import atomic_path, write_synced


class MapError(Exception):
    """A map file that cannot be read; the message names the file."""


def write_map(path, array) -> None:
    """Write a (H, W) or (H, W, C) float array as a COLMAP ``.bin`` map, atomically."""
    a = np.asarray(array, dtype="<f4")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3:
        raise ValueError(f"{path}: a map must be (H, W) or (H, W, C), got shape {a.shape}")
    h, w, c = a.shape
    header = f"{w}&{h}&{c}&".encode("ascii")
    planar = np.ascontiguousarray(a.transpose(2, 0, 1))  # (C, H, W): COLMAP's layout
    with atomic_path(path, suffix=".bin") as tmp:
        write_synced(tmp, header + planar.tobytes())


def read_map(path) -> np.ndarray:
    """Read a COLMAP ``.bin`` map: (H, W) for one channel, else (H, W, C), float32."""
    path = Path(path)
    data = path.read_bytes()
    fields, pos = [], 0
    for _ in range(3):
        end = data.find(b"&", pos)
        if end < 0 or end - pos > 12:
            raise MapError(f"{path}: not a COLMAP map (no 'W&H&C&' header)")
        try:
            fields.append(int(data[pos:end]))
        except ValueError:
            raise MapError(f"{path}: not a COLMAP map (bad header {data[:40]!r})") from None
        pos = end + 1
    w, h, c = fields
    expected = w * h * c * 4
    if w <= 0 or h <= 0 or c <= 0 or len(data) - pos != expected:
        raise MapError(f"{path}: header says {w}x{h}x{c} ({expected} bytes) but {len(data) - pos} bytes follow")
    planar = np.frombuffer(data, dtype="<f4", offset=pos).reshape(c, h, w)
    out = planar.transpose(1, 2, 0).astype(np.float32)  # copy: writable, native order
    return out[:, :, 0] if c == 1 else out


def is_whole(path) -> bool:
    """True when ``path`` is a map whose header's size matches the file's (reads the header only)."""
    try:
        with open(path, "rb") as f:
            head = f.read(40)
        w, h, c = (int(field) for field in head.split(b"&")[:3])
        return w > 0 and h > 0 and c > 0 and Path(path).stat().st_size == len(f"{w}&{h}&{c}&") + w * h * c * 4
    except (OSError, ValueError):
        return False


def map_paths(dense_dir, image_name: str, kind: str) -> tuple[Path, Path]:
    """(depth, normal) paths of ``image_name`` for ``kind`` "photometric" or "geometric",
    named as COLMAP names them: ``stereo/depth_maps/<name>.<kind>.bin``."""
    stereo = Path(dense_dir) / "stereo"
    return (stereo / "depth_maps" / f"{image_name}.{kind}.bin",
            stereo / "normal_maps" / f"{image_name}.{kind}.bin")


def write_configs(dense_dir, sources: dict, fusion_names=None) -> None:
    """Write ``stereo/patch-match.cfg`` and ``stereo/fusion.cfg``.

    ``sources``: image name -> list of source image names, or an int N (written as
    COLMAP's ``__auto__, N``). ``fusion_names``: the images fusion should read (all
    of ``sources`` by default). COLMAP reads patch-match.cfg as pairs of lines (name,
    then sources) and fusion.cfg as one name per line.
    """
    stereo = Path(dense_dir) / "stereo"
    lines = []
    for name, src in sources.items():
        lines.append(name)
        lines.append(f"__auto__, {int(src)}" if isinstance(src, int) else ", ".join(src))
    _write_text(stereo / "patch-match.cfg", "\n".join(lines) + "\n")
    names = list(sources) if fusion_names is None else list(fusion_names)
    _write_text(stereo / "fusion.cfg", "".join(f"{n}\n" for n in names))


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        write_synced(tmp, text.encode("utf-8"))
