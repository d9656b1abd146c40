"""Panel box and operators of this stage (not built yet: #6)."""

LABEL = "Recolour Textures"
ICON = "COLOR"
Settings = None
classes = ()


def draw(layout, context):
    layout.label(text="Not built yet (#6)")
