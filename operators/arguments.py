"""Stage options as operator arguments: ``bpy.ops.uw.enhance_images(input_dir=..., method='adams')``.

A stage operator carries copies of its settings' properties (:func:`settings_arguments`);
those a call does not give are filled from the scene's settings, the panel's
(:func:`fill_from_settings`), so the panel's button and a script share one code path and
the redo panel shows what was used.
"""

import dataclasses

import bpy

from ..uw_addon.options import declared


def settings_arguments(settings_class, names) -> dict:
    """Annotations for an operator: the named properties of ``settings_class``, with the
    same name, type, range and tooltip. SKIP_SAVE: a property not given in a call comes
    from the scene's settings, never from the operator's last run."""
    arguments = {}
    for name in names:
        deferred = settings_class.__annotations__[name]
        keywords = dict(deferred.keywords)
        keywords["options"] = set(keywords.get("options", {"ANIMATABLE"})) | {"SKIP_SAVE"}
        arguments[name] = deferred.function(**keywords)
    return arguments


def with_arguments(cls, settings_class, names):
    """``cls`` with the named settings as its operator properties (before registration)."""
    cls.__annotations__ = {**settings_arguments(settings_class, names), **cls.__dict__.get("__annotations__", {})}
    cls.argument_names = tuple(names)
    return cls


def fill_from_settings(operator, settings):
    """The operator's arguments a call did not give, taken from ``settings``; returns the
    operator, whose attributes are now the options of this run."""
    for name in operator.argument_names:
        if not operator.properties.is_property_set(name):
            setattr(operator, name, getattr(settings, name))
    return operator


def option_properties(cls, names, rename=None) -> dict:
    """Blender properties for the declared options ``names`` of the core's options class ``cls``
    (:mod:`uw_addon.options`): the same default, range, choices and help, so the panel cannot
    drift from the command line. ``rename``: {property name: field name} where they differ."""
    fields = {d.name: d for d in declared(cls)}
    properties = {}
    for prop, field in _pairs(names, rename):
        d = fields[field]
        o = d.option
        keywords = {"name": o.label or field.replace("_", " ").title(), "description": _tooltip(d)}
        if bool in d.kinds:
            properties[prop] = bpy.props.BoolProperty(default=bool(d.default), **keywords)
        elif o.values:
            items = [c if isinstance(c, tuple) else (c, c.replace("_", " ").title(), "") for c in o.choices]
            properties[prop] = bpy.props.EnumProperty(items=items, default=d.default, **keywords)
        elif o.presets:  # a number from a menu: the menu's items are its values as text
            items = [(str(value), label, description) for value, label, description in o.presets]
            properties[prop] = bpy.props.EnumProperty(items=items, default=str(d.default), **keywords)
        elif str in d.kinds:
            properties[prop] = bpy.props.StringProperty(default=d.default or "", **keywords)
        else:
            kind = bpy.props.IntProperty if int in d.kinds else bpy.props.FloatProperty
            bounds = {key: value / o.scale for key, value in (("min", o.low), ("max", o.high)) if value is not None}
            if kind is bpy.props.IntProperty:
                bounds = {key: int(value) for key, value in bounds.items()}
            properties[prop] = kind(default=d.default // o.scale if o.scale != 1 else d.default, **bounds, **keywords)
    return properties


def options_from_properties(cls, settings, names, rename=None, base=None):
    """``base`` (default ``cls()``) with the options ``names`` taken from the properties of
    ``settings`` (an empty string is an unset option)."""
    fields = {d.name: d for d in declared(cls)}
    values = {}
    for prop, field in _pairs(names, rename):
        if not hasattr(settings, prop):  # an operator that carries only some of the settings
            continue
        value = property_value(fields[field], getattr(settings, prop))
        if value == "" and fields[field].optional:
            value = None
        elif fields[field].option.scale != 1:
            value *= fields[field].option.scale
        values[field] = value
    return dataclasses.replace(base if base is not None else cls(), **values)


def property_value(d, value):
    """A property's value as the option takes it (a preset menu's text is its number)."""
    return int(value) if d.option.presets else value


def _pairs(names, rename):
    rename = rename or {}
    return [(prop, rename.get(prop, prop)) for prop in names]


def _tooltip(d) -> str:
    text = d.option.help[:1].upper() + d.option.help[1:]
    shown = d.option.range_text() if bool not in d.kinds and not d.option.values else ""
    return f"{text} ({shown})" if shown else text
