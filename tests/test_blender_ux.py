"""Issue 15: the extension as Blender users expect it (tooltips, sub-panels, File > Import,
operator arguments, coloured points). Background Blender: no window, so the panels draw
into a recording layout."""

import re

import pytest

# A tooltip says what a number means: a range or unit in its words.
UNIT_OR_RANGE = re.compile(r"\d|pixel|fraction|spacing|texel|keypoint|photo|tiles|neighbours|rounds|multiple", re.I)


def extension_classes():
    """Every class the extension registers, with its properties' RNA (an operator's own
    properties are on its RNA type, not on the Python class)."""
    import bpy

    from uw_photogrammetry import operators
    from uw_photogrammetry.operators import properties
    classes = [cls for module in (operators.common,) + operators.STAGE_MODULES for cls in module.classes]
    classes += [cls for cls in getattr(operators, "EXTRA_CLASSES", ())]
    found = []
    for cls in classes:
        if issubclass(cls, bpy.types.Operator):
            category, name = cls.bl_idname.split(".")
            found.append((cls.bl_idname, getattr(getattr(bpy.ops, category), name).get_rna_type()))
        elif hasattr(cls, "bl_rna") and issubclass(cls, (bpy.types.PropertyGroup, bpy.types.AddonPreferences)):
            found.append((cls.__name__, cls.bl_rna))
    found.append(("UW_PG_settings", properties._settings_class.bl_rna))
    found.append(("Scene", bpy.types.Scene.bl_rna))
    return found


def test_every_property_and_operator_has_a_one_line_tooltip(extension):
    import bpy
    problems, seen = [], 0

    def check(where, text):
        if not text.strip():
            problems.append(f"{where}: no tooltip")
        elif re.search(r"\s\s|\n|\t", text):
            problems.append(f"{where}: raw whitespace in {text!r}")

    for owner, rna in extension_classes():
        if owner.startswith("uw."):
            check(owner, rna.description)
        for prop in rna.properties:
            if prop.identifier in ("rna_type", "name") or (owner == "Scene" and prop.identifier != "uw"):
                continue
            seen += 1
            where = f"{owner}.{prop.identifier}"
            check(where, prop.description)
            if prop.type == "ENUM":
                for item in prop.enum_items:
                    check(f"{where}['{item.identifier}']", item.description)
            if prop.type in ("INT", "FLOAT") and not UNIT_OR_RANGE.search(prop.description):
                problems.append(f"{where}: a number without its unit or range: {prop.description!r}")
    assert seen > 60
    assert not problems, "\n".join(problems)
