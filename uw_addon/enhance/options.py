"""The options of the enhance stage, one object shared by the operator, the CLI and the tests."""

from __future__ import annotations

import re
from dataclasses import dataclass

from ..options import option, validate


@dataclass
class EnhanceOptions:
    """Everything the enhance stage needs; shared by the operator, the CLI and tests."""

    method: str = option("adams", "how each photo is enhanced", choices=(
        ("adams", "Adams (CLAHE + grey world)", "Local enhancement of each photo"),
        ("noise-aware", "Noise-aware (multi-exposure)", "Aldeeb & Hellwich: average exposures per viewpoint, "
                                                         "noise-limited tone mapping, one band")),
        panel="main", label="Method")
    # Adams
    tile: int = option(16, "CLAHE tile grid, tiles per side (more tiles: more local contrast)", low=1, high=256,
                       panel="main", label="Tile Grid")
    clip_limit: float = option(1.0, "CLAHE clip limit, a multiple of the mean histogram bin (higher: stronger "
                                    "contrast and noise)", low=0.0, high=40.0, panel="main", label="Clip Limit")
    use_mask: bool = option(True, "grey-world statistics inside the OTSU mask only (off: the whole photo)",
                            flag="--mask", panel="advanced", label="OTSU Mask")
    mask_side: str = option("bright", "which side of the OTSU threshold of L is the mask", choices=(
        ("bright", "Bright", "Pixels brighter than the threshold (a lit subject)"),
        ("dark", "Dark", "Pixels darker than the threshold (a dark subject)")), panel="advanced", label="Mask Side")
    strength: float = option(1.0, "grey-world colour shift: 0 none, 1 the mask's means moved to neutral, up to "
                                  "2 beyond", low=0.0, high=2.0, panel="main", label="Colour Shift")
    # noise-aware (Aldeeb & Hellwich)
    fpn_file: str | None = option(None, "fixed-pattern-noise calibration (.npz) to subtract (unset: none)",
                                  flag="--fpn", metavar="NPZ")
    group: str = option("subfolder", "how the exposures of one viewpoint are found", choices=(
        ("subfolder", "Sub-folders", "One sub-folder of photos per viewpoint"),
        ("pattern", "Name Pattern", "Photos whose names match the pattern's group 1")),
        panel="main", label="Viewpoints")
    group_pattern: str = option(r"^(.*?)[_-]\d+$", "regular expression on the file stem; group 1 names the "
                                                    "viewpoint", panel="main", label="Pattern")
    band: str = option("green", "the one band the tone mapping is measured on", choices=(
        ("green", "Green", "The green channel (least attenuated under water)"),
        ("L", "L", "Lightness of CIE L*a*b*")), panel="advanced", label="Band")
    window: int = option(65, "side of the sliding tone-mapping window", low=3, high=1001, unit="px",
                         panel="advanced", label="Window")
    bins: int = option(256, "histogram bins of the tone mapping", low=2, high=65536)
    noise_cap: float = option(10.0 / 255.0, "3 sigma of the remaining noise allowed after amplification, "
                                            "in 0..1 of the full scale", low=0.0, high=1.0)
    # files
    suffix: str = option("", "appended to output names; needed to write into the photos' own folder",
                         panel="advanced", label="Suffix")
    jobs: int = option(1, "photos enhanced at once, one worker process each", low=1, high=256)
    jpeg_quality: int = option(95, "quality of JPEG outputs (100 best)", low=1, high=100)

    def validate(self) -> None:
        """ValueError (an :class:`OptionError`) naming the first option that is refused."""
        validate(self)
        check_group_pattern(self.group_pattern)


def check_group_pattern(pattern: str) -> None:
    """ValueError naming ``pattern`` when it is not a regular expression."""
    try:
        re.compile(pattern)
    except re.error as error:
        raise ValueError(f"the name pattern {pattern!r} is not a regular expression ({error})") from None

