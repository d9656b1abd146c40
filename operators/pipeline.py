"""Panel box and operators of this stage (not built yet: the pipeline issue)."""

LABEL = "Whole Pipeline"
ICON = "PLAY"
Settings = None
classes = ()


def draw(layout, context):
    layout.label(text="Not built yet (the pipeline issue)")
