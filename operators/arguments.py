"""Stage options as operator arguments: ``bpy.ops.uw.enhance_images(input_dir=..., method='adams')``.

A stage operator carries copies of its settings' properties (:func:`settings_arguments`);
those a call does not give are filled from the scene's settings, the panel's
(:func:`fill_from_settings`), so the panel's button and a script share one code path and
the redo panel shows what was used.
"""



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
