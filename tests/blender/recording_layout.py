"""A stand-in for Blender's ``UILayout`` that records what a panel draws (background Blender
draws no window)."""


class RecordingLayout:
    """Stands in for ``UILayout`` in background Blender: records what a panel draws."""

    def __init__(self, rows):
        self.rows = rows

    def _add(self, kind, **what):
        self.rows.append(dict(kind=kind, **what))

    def prop(self, data, identifier, **options):
        prop = data.bl_rna.properties[identifier]
        text = options.get("text", prop.name)
        self._add("prop", owner=type(data).__name__, identifier=identifier,
                  text=text or f"({prop.name}, no label)")

    def operator(self, idname, **options):
        self._add("operator", identifier=idname, text=options.get("text", ""))
        return type("OperatorProperties", (), {})()

    def label(self, **options):
        self._add("label", text=options.get("text", ""))

    def _sub(self, *args, **options):
        return RecordingLayout(self.rows)

    row = column = box = split = column_flow = grid_flow = _sub

    def panel(self, idname, **options):
        self._add("label", text=f"[section {idname}]")
        return RecordingLayout(self.rows), RecordingLayout(self.rows)

    def separator(self, **options):
        pass


def drawn(cls, context):
    rows = []
    cls.draw(type("Panel", (), {"layout": RecordingLayout(rows)})(), context)
    return rows
