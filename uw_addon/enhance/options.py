"""The options of the enhance stage, one object shared by the operator, the CLI and the tests."""

from __future__ import annotations

import re
from dataclasses import dataclass

METHODS = ("adams", "noise-aware")
MASK_SIDES = ("bright", "dark")


@dataclass
class EnhanceOptions:
    """Everything the enhance stage needs; shared by the operator, the CLI and tests."""

    method: str = "adams"
    # Adams
    tile: int = 16  # CLAHE tile grid (tiles per side)
    clip_limit: float = 1.0
    use_mask: bool = True  # grey-world statistics inside the OTSU mask only
    mask_side: str = "bright"  # which side of the OTSU threshold is the mask
    strength: float = 1.0  # 0 = no colour shift, 1 = means moved to neutral
    # noise-aware (Aldeeb & Hellwich)
    fpn_file: str | None = None  # calibration made by noise_aware.calibrate_fpn
    group: str = "subfolder"  # how exposures are grouped per viewpoint: subfolder | pattern
    group_pattern: str = r"^(.*?)[_-]\d+$"  # group 1 of the file stem names the viewpoint
    band: str = "green"  # green | L
    window: int = 65  # sliding window side in pixels
    bins: int = 256
    noise_cap: float = 10.0 / 255.0  # 3 sigma of the remaining noise after amplification
    # files
    suffix: str = ""  # appended to output stems; required to write into the input folder
    jobs: int = 1
    jpeg_quality: int = 95

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, not {self.method!r}")
        if self.mask_side not in MASK_SIDES:
            raise ValueError(f"mask side must be 'bright' or 'dark', not {self.mask_side!r}")
        if not 1 <= int(self.tile) <= 256:
            raise ValueError(f"tile grid must be 1..256, not {self.tile}")
        if not self.clip_limit >= 0:
            raise ValueError(f"clip limit must be >= 0, not {self.clip_limit}")
        if not 0.0 <= self.strength <= 2.0:
            raise ValueError(f"strength must be 0..2, not {self.strength}")
        if self.jobs < 1:
            raise ValueError(f"jobs must be >= 1, not {self.jobs}")
        if self.group not in ("subfolder", "pattern"):
            raise ValueError(f"group must be 'subfolder' or 'pattern', not {self.group!r}")
        if self.band not in ("green", "L"):
            raise ValueError(f"band must be 'green' or 'L', not {self.band!r}")
        check_group_pattern(self.group_pattern)


def check_group_pattern(pattern: str) -> None:
    """ValueError naming ``pattern`` when it is not a regular expression."""
    try:
        re.compile(pattern)
    except re.error as error:
        raise ValueError(f"the name pattern {pattern!r} is not a regular expression ({error})") from None
