"""Panel box and operators of this stage (not built yet: #4)."""

LABEL = "Import COLMAP"
ICON = "IMPORT"
Settings = None
classes = ()


def draw(layout, context):
    layout.label(text="Not built yet (#4)")
