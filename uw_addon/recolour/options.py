"""What recolouring takes and gives: options, texture pages, per-page figures and the result."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..options import option

BACKUP_FOLDER = "uw_recolour_backup"
MANIFEST = "manifest.json"
LOCK = "recolour.lock"  # beside the manifest: one recolour or restore at a time per backup folder
LINEAR_SUFFIXES = {".exr", ".hdr"}
# A LAB shift moves every unclipped colour by its length in ΔE (CIE76); under this length a run writes
# nothing (and backs nothing up). Measured: a run leaves a cast of about 0.07 on 8-bit PNG and 0.1-0.3
# on JPEG (its re-encode), and every JPEG re-encode moves texels by up to 20 levels, so a second run
# would only add loss. Counting levels instead fails: a shift of 0.3 moves 20% of all 8-bit colours by
# 2 levels or more (up to 12 where a channel is near 0), so such a rule would still rewrite the JPEGs.
NEUTRAL_DELTA_E = 0.5


class RecolourError(Exception):
    """A failure the user can act on (no covered texels, nothing to recolour...)."""


class BackupFolderError(RecolourError):
    """A backup folder that cannot be created or written: :func:`recolour` skips its textures
    (each reported by name) and goes on with the others; :func:`restore` raises it."""


@dataclass
class RecolourOptions:
    # why: docs/decisions/recolour-strength.md
    strength: float = option(1.0, "fraction of the cast removed, measured after the conversion back and its "
                                  "clipping; a shift under 0.5 delta E is not written", low=0.0, high=1.0,
                             panel="main", label="Strength")
    use_otsu: bool = option(False, "measure the cast only over texels brighter than OTSU's threshold of L",
                            flag="--otsu", panel="advanced", label="OTSU Mask")
    erode_px: int = option(1, "texels eroded off the UV coverage", low=0, high=8, unit="texels", flag="--erode",
                           panel="advanced", label="Erode")
    backup_dir: str | None = option(None, "backup folder (unset: uw_recolour_backup/ beside the textures)",
                                    metavar="DIR")
    jpeg_quality: int = option(95, "quality for JPEG textures (100 best)", low=1, high=100)
    picture: str | None = option(None, "write a PNG with before/after swatches and a/b histograms", metavar="PNG")
    dry_run: bool = option(False, "measure and report the cast; write nothing")
    band_rows: int = option(1024, "rows per band on the float path (memory)", low=1)
    cache_bytes: int = option(1 << 30, "decoded pages kept between the statistics and the correction pass "
                                       "(0: strictly one page in memory at a time, each read twice)", low=0,
                              unit="MB", scale=1 << 20, flag="--page-cache")
    table_min_texels: int = option(1 << 24, "8-bit pages of at least this many texels use the exact colour "
                                            "table", low=0)
    solve_texels: int = option(1 << 20, "texels drawn over all pages to find the shift that survives "
                                        "clipping", low=1)


@dataclass
class TexturePage:
    """One texture page: a file (``path``), encoded bytes (``data``: a packed image) or an array.

    ``coverage``: None (every texel counts), a bool (H, W) mask, or a function
    ``(height, width) -> mask`` called when the page is read (keeps memory low).
    ``linear``: the pixel values are linear light (EXR); None guesses from the suffix.
    Outputs: ``new_data`` (encoded bytes for ``data`` pages), ``new_array`` (for arrays).
    """
    name: str
    path: Path | None = None
    data: bytes | None = None
    suffix: str = ""
    array: np.ndarray | None = None
    coverage: object = None
    linear: bool | None = None
    new_data: bytes | None = None
    new_array: np.ndarray | None = None

    def __post_init__(self):
        if self.path is not None:
            self.path = Path(self.path)
            self.suffix = self.suffix or self.path.suffix
        self.suffix = self.suffix.lower()

    @property
    def is_linear(self) -> bool:
        return self.linear if self.linear is not None else self.suffix in LINEAR_SUFFIXES


@dataclass
class PageStats:
    name: str
    width: int = 0
    height: int = 0
    dtype: str = ""
    channels: int = 0
    covered: int = 0                 # texels counted (coverage, and OTSU when asked)
    mean_ab: tuple = (float("nan"), float("nan"))
    mean_ab_after: tuple = (float("nan"), float("nan"))


@dataclass
class RecolourResult:
    pages: list = field(default_factory=list)     # PageStats of the pages recoloured
    cast_before: tuple = (0.0, 0.0)
    cast_after: tuple = (0.0, 0.0)
    shift: tuple = (0.0, 0.0)                     # as computed; not applied when ``written`` is empty
    target_cast: tuple = (0.0, 0.0)               # (1 - strength) x cast_before: where the shift aims
    # cast_after - target_cast over every counted texel (predicted from the sample on a dry run)
    residual_cast: tuple = (0.0, 0.0)
    otsu_l: float | None = None                   # L threshold (0..100) when use_otsu
    written: list = field(default_factory=list)   # names
    skipped: list = field(default_factory=list)   # (name, reason)
    warnings: list = field(default_factory=list)
    backups: list = field(default_factory=list)   # every backup folder this run used, sorted
    undone: list = field(default_factory=list)    # textures an interrupted run had replaced, put back first
    picture: str | None = None

    @property
    def backup(self) -> str | None:
        """The first of ``backups`` (None: no file backed up)."""
        return self.backups[0] if self.backups else None

    def as_dict(self) -> dict:
        def ab(pair):  # JSON has no NaN: a page without covered texels has no mean
            return [None if v != v else round(float(v), 3) for v in pair]
        return {
            "images": [p.name for p in self.pages],
            "cast_before": ab(self.cast_before),
            "cast_after": ab(self.cast_after),
            "shift": ab(self.shift),
            "target_cast": ab(self.target_cast),
            "residual_cast": ab(self.residual_cast),
            "otsu_l": self.otsu_l,
            "pages": [{"name": p.name, "size": [p.width, p.height], "dtype": p.dtype, "covered": p.covered,
                       "mean_ab": ab(p.mean_ab), "mean_ab_after": ab(p.mean_ab_after)} for p in self.pages],
            "written": list(self.written),
            "failed": [{"image": n, "reason": r} for n, r in self.skipped],
            "warnings": list(self.warnings),
            "backup": self.backup,
            "backups": list(self.backups),
            "undone": list(self.undone),
            "picture": self.picture,
        }
