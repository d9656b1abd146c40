"""The option registry: each option is declared once, on its stage's options dataclass.

``field: int = option(16, "CLAHE tiles per side", low=1, high=256)`` binds the default, the
range or choices, the unit, a one-line help, the command-line flag and where the panel shows
it to the field, as COLMAP's ``OptionManager`` binds each option to its struct field. The
command line (:func:`add_arguments`, :func:`from_args`, :func:`to_argv`), the checks
(:func:`validate`), the TOML config (``pipeline/config.py``), the Blender properties
(``operators/arguments.py``) and ``docs/options.md`` (:func:`markdown`) are derived from it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import types
import typing


@dataclasses.dataclass(frozen=True)
class Option:
    help: str                     # one line: what it is (the unit and range are added where shown)
    low: float | None = None      # smallest allowed value (numbers)
    high: float | None = None     # largest allowed value
    choices: tuple = ()           # allowed values; an item may be (value, label, description) for the panel
    unit: str = ""                # e.g. "px", "texels", "MB"
    flag: str = ""                # the CLI flag ("" : --name-with-dashes); a bool's gives --flag / --no-flag,
    #                               or only the switch-off when it is spelt --no-x
    panel: str | None = None      # "main" or "advanced": the Blender panel shows it there
    label: str = ""               # its name in the panel ("" : from the field name)
    scale: int = 1                # the CLI and panel give value / scale (e.g. MB for a field in bytes)
    metavar: str | None = None
    presets: tuple = ()           # (value, label, description): the panel offers a number as this menu
    off: str = ""                 # a bool's command-line switch that turns it off (e.g. --sparse), alone

    @property
    def values(self) -> tuple:
        return tuple(c[0] if isinstance(c, tuple) else c for c in self.choices)

    def range_text(self, field_units: bool = False) -> str:
        """The allowed values, as the command line and the panel give them (``field_units``: as the
        field and the config hold them, which differ where ``scale`` is not 1)."""
        if self.values:
            return "one of " + ", ".join(map(str, self.values))
        scale = 1 if field_units else self.scale
        unit = "" if field_units and self.scale != 1 else self.unit
        low, high = (None if b is None else b / scale for b in (self.low, self.high))
        text = f"{_num(low)}..{_num(high)}" if low is not None and high is not None else \
            f">= {_num(low)}" if low is not None else f"<= {_num(high)}" if high is not None else ""
        return f"{text} {unit}".strip() if text else unit


def _num(value) -> str:
    return str(int(value)) if float(value).is_integer() else repr(value)


def option(default, help: str, **declaration):
    """A dataclass field with its :class:`Option` declaration."""
    return dataclasses.field(default=default, metadata={"option": Option(help=help, **declaration)})


class OptionError(ValueError):
    """An option's value is refused; ``key`` is its dotted path in the options object."""

    def __init__(self, key: str, message: str, problem: str = ""):
        super().__init__(f"{key} {message}")
        self.key = key
        self.reason = message
        self.problem = problem or message  # the reason without the value, for a message that shows it


@dataclasses.dataclass(frozen=True)
class Declared:
    name: str
    option: Option
    kinds: tuple      # the plain types the field takes (bool, int, float, str)
    default: object
    optional: bool    # None is allowed (unset)


def declared(cls) -> list:
    """The declared options of an options dataclass (a class or an instance), in field order."""
    hints = typing.get_type_hints(cls if isinstance(cls, type) else type(cls))
    found = []
    for f in dataclasses.fields(cls):
        if "option" not in f.metadata:
            continue
        args = typing.get_args(hints[f.name]) if _is_union(hints[f.name]) else (hints[f.name],)
        kinds = tuple(a for a in args if a is not type(None))
        found.append(Declared(f.name, f.metadata["option"], kinds, f.default, type(None) in args))
    return found


def _is_union(hint) -> bool:
    return isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union


def nested(obj) -> list:
    """(field name, value) of the options dataclasses inside ``obj`` (e.g. ``filter``)."""
    return [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)
            if dataclasses.is_dataclass(getattr(obj, f.name)) and not isinstance(getattr(obj, f.name), type)]


def check(d: Declared, value, key: str):
    """``value`` for the option ``d`` (an int given for a float becomes a float); OptionError
    naming ``key`` when it has the wrong type, is not finite, out of range or not a choice."""
    o = d.option
    if value is None:
        if d.optional:
            return None
        raise OptionError(key, "must be set")
    if isinstance(value, bool):  # bool is an int in Python; not an option's
        if bool not in d.kinds:
            raise OptionError(key, f"must be {_wanted(d)}, not {_shown(value)}")
    elif isinstance(value, int) and int not in d.kinds and float in d.kinds:
        value = float(value)
    elif not isinstance(value, d.kinds):
        raise OptionError(key, f"must be {_wanted(d)}, not {_shown(value)}")
    if isinstance(value, float) and not math.isfinite(value):
        raise OptionError(key, f"must be a finite number, not {value!r}")
    if o.values and value not in o.values:
        raise OptionError(key, f"{value!r} is not one of {', '.join(map(repr, o.values))}")
    if not isinstance(value, bool) and isinstance(value, (int, float)) and (
            (o.low is not None and value < o.low) or (o.high is not None and value > o.high)):
        problem = f"is out of range: must be {o.range_text(field_units=True)}"
        raise OptionError(key, f"{value!r} {problem}", problem)
    return value


def _shown(value) -> str:
    """A value as the config file spells it (true, "text", 1.5)."""
    return json.dumps(value, default=str)


def _wanted(d: Declared) -> str:
    return " or ".join({bool: "true/false", int: "an integer", float: "a number", str: "a string"}[k]
                       for k in d.kinds)


def validate(obj, prefix: str = "") -> None:
    """Every declared option of ``obj`` and of the options objects inside it, checked
    (:func:`check`); the first refused one raises OptionError with its dotted key."""
    for d in declared(obj):
        check(d, getattr(obj, d.name), prefix + d.name)
    for name, inner in nested(obj):
        validate(inner, f"{prefix}{name}.")


def panel_options(cls, panel: str | None = None) -> tuple:
    """The names of ``cls``'s options that the Blender panel shows (only those in ``panel``:
    "main" or "advanced", when given)."""
    return tuple(d.name for d in declared(cls) if d.option.panel and panel in (None, d.option.panel))


# --- the command line ----------------------------------------------------------------------

def flag_of(d: Declared) -> str:
    return d.option.flag or "--" + d.name.replace("_", "-")


def help_of(d: Declared, default=dataclasses.MISSING, field_units: bool = False) -> str:
    """The help line with the range and the default, as the command line shows it (``field_units``:
    as the config holds the value)."""
    o = d.option
    default = d.default if default is dataclasses.MISSING else default
    parts = [o.range_text(field_units)] if o.range_text(field_units) and bool not in d.kinds else []
    if default is not None:
        shown = default / o.scale if o.scale != 1 and not field_units else default
        parts.append(f"default {'on' if shown is True else 'off' if shown is False else _plain(shown)}")
    return o.help + (f" ({'; '.join(parts)})" if parts else "")


def _plain(value) -> str:
    return _num(value) if isinstance(value, (int, float)) else str(value)


def _parse(d: Declared, flag: str):
    """An argparse ``type`` that refuses what :func:`check` refuses (a usage error, exit 2)."""
    kind = next(k for k in (int, float, str) if k in d.kinds)

    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") \
                from None
        try:
            return check(d, value * d.option.scale if d.option.scale != 1 else value, flag)
        except OptionError as error:  # the value as the user typed it
            raise argparse.ArgumentTypeError(f"{text} {error.problem}" if error.problem != error.reason
                                             else error.reason) from None
    parse.__name__ = kind.__name__  # argparse names the type in some of its own messages
    return parse


def add_arguments(parser, cls, names=None, dest_prefix: str = "", flags: dict | None = None,
                  defaults: dict | None = None) -> None:
    """An argument per declared option of ``cls`` (only ``names`` when given), its value in
    ``args.<dest_prefix><name>``. ``flags``: {name: flag} where this command spells it otherwise;
    ``defaults``: {name: default} where this command's differs (``argparse.SUPPRESS``: left out
    of ``args`` unless given)."""
    flags, defaults = flags or {}, defaults or {}
    for d in declared(cls):
        if names is not None and d.name not in names:
            continue
        flag = flags.get(d.name) or d.option.off or flag_of(d)
        default = defaults.get(d.name, d.default)
        shown = d.default if default is argparse.SUPPRESS else default
        keywords = dict(dest=dest_prefix + d.name, default=default, help=help_of(d, shown))
        if bool in d.kinds:  # --flag / --no-flag; a flag given as --no-x is that switch alone
            if flag.startswith("--no-") or flag == d.option.off:  # the switch that turns it off, alone
                keywords["help"] = f"switch off: {d.option.help}"
                parser.add_argument(flag, action="store_false", **keywords)
            else:
                parser.add_argument(flag, action=argparse.BooleanOptionalAction, **keywords)
            continue
        if d.option.values:
            keywords["choices"] = d.option.values
        else:
            keywords["type"] = _parse(d, flag)
        metavar = d.option.metavar or (None if d.option.values else d.option.unit.upper()
                                       or ("N" if int in d.kinds else "X" if float in d.kinds else None))
        parser.add_argument(flag, metavar=metavar, **keywords)


def from_args(cls, args, names=None, dest_prefix: str = "", base=None):
    """``base`` (default ``cls()``) with the declared options found in ``args`` (None: not given)."""
    values = {}
    for d in declared(cls):
        if names is not None and d.name not in names:
            continue
        value = getattr(args, dest_prefix + d.name, None)
        if value is not None:
            values[d.name] = value
    return dataclasses.replace(base if base is not None else cls(), **values)


def to_argv(obj, names=None, flags: dict | None = None) -> list:
    """The command-line arguments that give ``obj``'s declared options (None: left out)."""
    flags = flags or {}
    argv = []
    for d in declared(obj):
        if names is not None and d.name not in names:
            continue
        value = getattr(obj, d.name)
        flag = flags.get(d.name) or d.option.off or flag_of(d)
        if value is None:
            continue
        if isinstance(value, bool) and (flag.startswith("--no-") or flag == d.option.off):
            argv += [] if value else [flag]
        elif isinstance(value, bool):
            argv.append(flag if value else "--no-" + flag[2:])
        else:
            shown = (value // d.option.scale if isinstance(value, int) else value / d.option.scale) \
                if d.option.scale != 1 else value
            text = repr(float(shown)) if isinstance(shown, float) else str(shown)
            argv += [f"{flag}={text}"] if text.startswith("-") else [flag, text]  # "-x" would read as a flag
    return argv


# --- docs/options.md -----------------------------------------------------------------------

def markdown(tables) -> str:
    """``docs/options.md``: a table per options class; ``tables``: [(title, class)]."""
    out = ["# Options", "", "Written by `python tools/options_doc.py` from the option registry "
           "(`uw_addon/options.py`); each option is declared once, on its stage's options dataclass. The "
           "pipeline's TOML config has a table per section below, its keys the options' names.", ""]
    for title, cls in tables:
        out += [f"## [{title}]", "", "| key | flag | default | range | panel | what it is |",
                "| --- | --- | --- | --- | --- | --- |"]
        for d in declared(cls):
            default = "unset" if d.default is None else str(d.default).lower() if isinstance(d.default, bool) \
                else _plain(d.default)
            flag = f"`{flag_of(d)}`" + (f" (in {d.option.unit})" if d.option.scale != 1 else "")
            out.append(f"| `{d.name}` | {flag} | {default} | {d.option.range_text(field_units=True)} | "
                       f"{d.option.panel or ''} | {d.option.help} |")
        out.append("")
    return "\n".join(out)
