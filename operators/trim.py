"""Panel box and operators of this stage (not built yet: #5)."""

LABEL = "Trim Cocoon"
ICON = "MOD_DECIM"
Settings = None
classes = ()


def draw(layout, context):
    layout.label(text="Not built yet (#5)")
