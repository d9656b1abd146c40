"""Writes docs/options.md from the option registry (tests/test_options.py checks it is current)."""

import sys
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: the import-order crash)

ROOT = Path(__file__).resolve().parent.parent


def text() -> str:
    from uw_addon.options import markdown  # lazy: after __main__ put the repository on sys.path
    from uw_addon.pipeline.config import SECTIONS  # lazy: the same
    return markdown([(table, cls) for table, cls, _ in SECTIONS])


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))  # a tool run from the repository, not extension code
    (ROOT / "docs" / "options.md").write_text(text(), encoding="utf-8")
    print(ROOT / "docs" / "options.md")
