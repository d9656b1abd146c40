"""uw_addon.io: file formats, atomic writes."""
