"""The recolour stage: one global grey world over all texture pages of an object, in place.

``cast`` is the colour maths, ``pages`` reads and writes pages in their own format,
``backup`` keeps the originals and restores them, ``engine`` runs the two passes;
``picture`` draws the before/after.
"""

from .backup import default_backup_dir, relocate_backups, restore
from .engine import recolour
from .options import (LOCK, MANIFEST, NEUTRAL_DELTA_E, BackupFolderError, PageStats, RecolourError,
                      RecolourOptions, RecolourResult, TexturePage)

__all__ = ["LOCK", "MANIFEST", "NEUTRAL_DELTA_E", "BackupFolderError", "PageStats", "RecolourError",
           "RecolourOptions", "RecolourResult", "TexturePage", "default_backup_dir", "recolour",
           "relocate_backups", "restore"]
