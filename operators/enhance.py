"""Panel box and operators of this stage (not built yet: #3)."""

LABEL = "Enhance Photos"
ICON = "IMAGE_DATA"
Settings = None
classes = ()


def draw(layout, context):
    layout.label(text="Not built yet (#3)")
