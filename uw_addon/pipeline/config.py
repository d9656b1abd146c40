"""The pipeline's options as one TOML file: ``pipeline --write-config`` / ``--config``.

A table per options object of :class:`.stages.PipelineOptions` (:data:`SECTIONS`), its keys
that object's declared options (:mod:`uw_addon.options`), each written with its help as a
comment, so the file cannot drift from the code. Every value is checked as it is read (type,
range, choice, finite) and a refusal names the file, the line and the key, before any stage
runs. Precedence: the defaults, then the file, then what the command line or the panel gives.
A key whose default is unset is written commented out (TOML has no null).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import re
import tomllib
from pathlib import Path

from ..blender.web import WebOptions
from ..dense.stage import DenseOptions
from ..enhance.options import EnhanceOptions
from ..io.files import atomic_write_text
from ..options import OptionError, check, declared, help_of
from ..reconstruct.reproj_filter import FilterOptions
from ..reconstruct.sfm import ReconstructOptions
from ..recolour.options import RecolourOptions
from ..surface.build import SurfaceOptions
from ..surface.meshing import MeshOptions
from ..surface.texture import TextureOptions
from ..trim.cocoon import TrimOptions
from ..executor import ClusterOptions
from .stages import PipelineOptions


class ConfigError(ValueError):
    """A config file or a value that cannot be used; the message names the file, the line and the key."""


# (table, options class, where the object sits in PipelineOptions), in pipeline order.
SECTIONS = (
    ("pipeline", PipelineOptions, ()),
    ("enhance", EnhanceOptions, ("enhance_options",)),
    ("reconstruct", ReconstructOptions, ("reconstruct_options",)),
    ("reconstruct.filter", FilterOptions, ("reconstruct_options", "filter")),
    ("dense", DenseOptions, ("dense_options",)),
    ("mesh", MeshOptions, ("surface_options", "mesh")),
    ("surface", SurfaceOptions, ("surface_options",)),
    ("trim", TrimOptions, ("surface_options", "trim")),
    ("texture", TextureOptions, ("surface_options", "texture")),
    ("recolour", RecolourOptions, ("recolour_options",)),
    ("web", WebOptions, ("web_options",)),
    ("cluster", ClusterOptions, ("cluster_options",)),
)
SECTIONS_BY_TABLE = {table: cls for table, cls, _ in SECTIONS}
# The pipeline picks the backup folder and writes no picture of its own.
LEFT_OUT = {"recolour": {"backup_dir", "picture", "dry_run"}}


def keys(table: str) -> dict:
    """{key: Declared} of one table."""
    cls = next(cls for name, cls, _ in SECTIONS if name == table)
    return {d.name: d for d in declared(cls) if d.name not in LEFT_OUT.get(table, ())}


def defaults() -> dict:
    """{table: {key: default}} for every option of every stage (None: unset)."""
    return {name: {key: d.default for key, d in keys(name).items()} for name, _, _ in SECTIONS}


# --- reading -------------------------------------------------------------------------------

_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\-\s\"]+?)\s*\]\]?")  # [table], or [[table]] to name
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")


def _key_lines(text: str) -> dict:
    """{(table, key): line number} and {(table, None): line of its header}, for messages."""
    lines, table = {}, ""
    for number, line in enumerate(text.splitlines(), 1):
        header = _HEADER.match(line)
        if header:
            table = header.group(1).replace('"', "").replace(" ", "")
            lines.setdefault((table, None), number)
            continue
        key = _KEY.match(line)
        if key:
            lines.setdefault((table, key.group(1)), number)
    return lines


def read_config(path) -> dict:
    """The file's {table: {key: value}}, every value checked: an unknown table or key, or a
    value of the wrong type, out of range, not a choice or not finite, is a :class:`ConfigError`
    naming the file, line and key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a byte-order mark is no key
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the config: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    lines = _key_lines(text)
    known = {name: keys(name) for name, _, _ in SECTIONS}

    def where(table, key=None):
        number = lines.get((table, key)) or lines.get((table, None))
        return f"{path}:{number}" if number else str(path)

    def unknown(what, name, choices, table, key=None):
        close = difflib.get_close_matches(name, choices, n=1)
        hint = f" (did you mean '{close[0]}'?)" if close else ""
        return ConfigError(f"{where(table, key)}: unknown {what} '{name}'{hint}")

    settings = {}

    def walk(table, values):
        if table not in known:
            raise unknown("table", f"[{table}]", [f"[{name}]" for name in known], table)
        for key, value in values.items():
            if isinstance(value, dict) and f"{table}.{key}" in known:
                walk(f"{table}.{key}", value)
                continue
            if key not in known[table]:
                raise unknown(f"key in [{table}]", key, list(known[table]), table, key)
            try:
                settings.setdefault(table, {})[key] = check(known[table][key], value, f"[{table}] {key}")
            except OptionError as error:
                raise ConfigError(f"{where(table, key)}: {error}") from None

    for table, values in data.items():
        if isinstance(values, list):  # [[table]]: an array of tables
            raise ConfigError(f"{where(table)}: [[{table}]] is an array of tables; the config has one [{table}]")
        if not isinstance(values, dict):
            raise unknown("key outside any table", table, [], "", table)
        walk(table, values)
    return settings


def check_settings(settings: dict, source: str = "") -> dict:
    """``settings`` with every value checked as :func:`read_config` checks a file's (for the
    values the command line or the panel gives); ConfigError naming ``source`` and the key."""
    checked = {}
    for table, values in settings.items():
        known = keys(table)
        for key, value in values.items():
            try:
                checked.setdefault(table, {})[key] = check(known[key], value, f"[{table}] {key}")
            except (OptionError, KeyError) as error:
                raise ConfigError(f"{source}: {error}" if source else str(error)) from None
    return checked


def merge(settings: dict, overrides: dict) -> dict:
    """``settings`` with ``overrides`` ({table: {key: value}}) on top (a new dict)."""
    merged = {table: dict(values) for table, values in settings.items()}
    for table, values in overrides.items():
        merged.setdefault(table, {}).update(values)
    return merged


def _replaced(obj, path, values):
    if not path:
        return dataclasses.replace(obj, **values)
    return dataclasses.replace(obj, **{path[0]: _replaced(getattr(obj, path[0]), path[1:], values)})


def options_from_settings(settings: dict) -> PipelineOptions:
    """The :class:`PipelineOptions` these settings ({table: {key: value}}, over the defaults) describe."""
    options = PipelineOptions()
    for table, _, path in reversed(SECTIONS):  # the inner objects first: the outer ones carry them
        values = settings.get(table) or {}
        if values:
            options = _replaced(options, path, values)
    if not options.trim:  # no trim options where the trim does not run
        options = _replaced(options, ("surface_options",), {"trim": None})
    return options


# --- writing -------------------------------------------------------------------------------

def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(value)  # a JSON string is a valid TOML basic string


def config_text(settings: dict) -> str:
    """Every option of every stage, with its value in ``settings`` and its help as a comment."""
    out = ["# uw_addon pipeline options: python -m uw_addon pipeline --config THIS_FILE",
           "# Options given on the command line override these; docs/options.md describes each.", ""]
    for name, _, _ in SECTIONS:
        out.append(f"[{name}]")
        for key, d in keys(name).items():
            value = settings.get(name, {}).get(key, d.default)
            comment = help_of(d, None, field_units=True)
            if value is None:
                out.append(f"# {key} =   # {comment} (unset by default)")
            else:
                out.append(f"{key} = {_toml_value(value)}  # {comment}")
        out.append("")
    return "\n".join(out)


def write_config(path, settings: dict) -> Path:
    """``path`` (written atomically): :func:`config_text` of ``settings``."""
    atomic_write_text(Path(path), config_text(settings))
    return Path(path)
