"""Panel box and operators of this stage (not built yet: #4)."""

LABEL = "Reconstruct"
ICON = "CAMERA_DATA"
Settings = None
classes = ()


def draw(layout, context):
    layout.label(text="Not built yet (#4)")
