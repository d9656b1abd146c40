"""The pipeline's options as one TOML file: ``pipeline --write-config`` / ``--config``.

Each table is one stage's option dataclass, and its keys are that dataclass's fields,
read from the dataclass itself (so the file cannot drift from the code): a new field
appears in the next ``--write-config`` with its default. The one-line comment beside a
key is, in this order, the pipeline's command-line help for it, the stage command's
help for an option of the same name, or the field's own comment or docstring entry.

Precedence: the dataclasses' defaults, then the file, then options given on the
command line. A field whose default is None (unset) is written commented out: TOML has
no null.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import json
import re
import tomllib
import types
import typing
from pathlib import Path


class ConfigError(ValueError):
    """A config file that cannot be used; the message names the file, the line and the key."""


def _sections():
    """(table, dataclass, fields left out): the stages' options, in pipeline order."""
    from .dense.stage import DenseOptions
    from .enhance.options import EnhanceOptions
    from .pipeline import PipelineOptions
    from .reconstruct.reproj_filter import FilterOptions
    from .reconstruct.sfm import ReconstructOptions
    from .recolour.options import RecolourOptions
    from .surface.build import SurfaceOptions
    from .surface.meshing import MeshOptions
    from .surface.texture import TextureOptions
    from .blender.web import WebOptions
    from .trim import TrimOptions
    return (
        # The stage switches; the stages' options are the other tables.
        ("pipeline", PipelineOptions, {"mesh_depth", "page_size", "max_pages", "from_stage", "until_stage"}),
        ("enhance", EnhanceOptions, set()),
        ("reconstruct", ReconstructOptions, {"filter"}),
        ("reconstruct.filter", FilterOptions, set()),
        ("dense", DenseOptions, set()),
        ("mesh", MeshOptions, set()),
        # use_dense follows [pipeline] dense; the pipeline always textures the mesh.
        ("surface", SurfaceOptions, {"use_dense", "texture_mesh"}),
        ("trim", TrimOptions, set()),
        ("texture", TextureOptions, set()),
        # The pipeline picks the backup folder and writes no picture of its own.
        ("recolour", RecolourOptions, {"backup_dir", "picture", "dry_run"}),
        ("web", WebOptions, set()),
    )


# The pipeline's own command-line options: dest -> (table, key, negated).
CLI_KEYS = {
    "no_enhance": ("pipeline", "enhance", True),
    "no_dense": ("pipeline", "dense", True),
    "no_trim": ("pipeline", "trim", True),
    "no_recolour": ("pipeline", "recolour", True),
    "no_glb": ("pipeline", "export_glb", True),
    "no_blender": ("pipeline", "blender", True),
    "dense_quality": ("dense", "quality", False),
    "dense_jobs": ("dense", "jobs", False),
    "mesh_depth": ("mesh", "depth", False),
    "page_size": ("texture", "page_size", False),
    "pages": ("texture", "max_pages", False),
    "matcher": ("reconstruct", "matcher", False),
    "shading": ("pipeline", "shading", False),
    "web": ("pipeline", "web", False),
    "web_faces": ("web", "max_faces", False),
    "web_page_size": ("web", "page_size", False),
}
# --sparse-quality sets these three keys of [reconstruct] (SPARSE_QUALITIES).
SPARSE_QUALITY_KEYS = ("max_image_size", "max_num_features", "max_num_matches")

# Stage commands whose option help names a field of the same name (dest == field).
_STAGE_COMMANDS = {"enhance": "enhance", "reconstruct": "reconstruct", "reconstruct.filter": "reconstruct",
                   "dense": "dense", "trim": "trim", "recolour": "recolour"}


def _scalar_fields(cls, left_out):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in left_out or f.name.startswith("_"):
            continue
        kinds = _kinds(hints[f.name])
        if kinds:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            yield f.name, kinds, default


def _kinds(hint):
    """The TOML-able types a field takes (None for a field that is not a plain value)."""
    args = typing.get_args(hint) if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union \
        else (hint,)
    kinds = tuple(a for a in args if a is not type(None))
    return kinds if kinds and all(k in (bool, int, float, str) for k in kinds) else None


def defaults() -> dict:
    """{table: {key: default}} for every option of every stage (None: unset)."""
    return {name: {key: default for key, _, default in _scalar_fields(cls, left_out)}
            for name, cls, left_out in _sections()}


# --- reading -------------------------------------------------------------------------------

_HEADER = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\s\"]+?)\s*\]")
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
    """The file's {table: {key: value}}, checked against the stages' options: an unknown
    table or key, or a value of the wrong type, is a :class:`ConfigError` naming the file,
    line and key."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read the config: {error}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{path}: not valid TOML: {error}") from None
    lines = _key_lines(text)
    known = {name: {key: kinds for key, kinds, _ in _scalar_fields(cls, left_out)}
             for name, cls, left_out in _sections()}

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
            settings.setdefault(table, {})[key] = _checked(value, known[table][key], where(table, key), table, key)

    for table, values in data.items():
        if not isinstance(values, dict):
            raise unknown("key outside any table", table, [], "", table)
        walk(table, values)
    return settings


def _checked(value, kinds, where, table, key):
    if isinstance(value, bool):  # bool is an int in Python; not in the config
        if bool in kinds:
            return value
    elif isinstance(value, int) and int in kinds:
        return value
    elif isinstance(value, (int, float)) and float in kinds:
        return float(value)
    elif isinstance(value, str) and str in kinds:
        return value
    wanted = " or ".join({bool: "true/false", int: "an integer", float: "a number", str: "a string"}[k]
                         for k in kinds)
    raise ConfigError(f"{where}: [{table}] {key} must be {wanted}, not {json.dumps(value, default=str)}")


def merge(settings: dict, overrides: dict) -> dict:
    """``settings`` with ``overrides`` ({table: {key: value}}) on top (a new dict)."""
    merged = {table: dict(values) for table, values in settings.items()}
    for table, values in overrides.items():
        merged.setdefault(table, {}).update(values)
    return merged


# --- writing -------------------------------------------------------------------------------

def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(value)  # a JSON string is a valid TOML basic string


def write_config(path, settings: dict, parser=None) -> Path:
    """Every option of every stage, with its value in ``settings`` and a one-line comment."""
    from .io.files import atomic_write_text
    comments = _comments(parser)
    out = ["# uw_addon pipeline options: python -m uw_addon pipeline --config THIS_FILE",
           "# Options given on the command line override these.", ""]
    for name, cls, left_out in _sections():
        out.append(f"[{name}]")
        for key, _, default in _scalar_fields(cls, left_out):
            value = settings.get(name, {}).get(key, default)
            comment = comments.get((name, key)) or _field_comment(cls, key)
            if value is None:
                out.append(f"# {key} =   # {comment} (unset by default)" if comment else f"# {key} =   # unset")
            else:
                out.append(f"{key} = {_toml_value(value)}" + (f"  # {comment}" if comment else ""))
        out.append("")
    atomic_write_text(Path(path), "\n".join(out))
    return Path(path)


def _one_line(text: str) -> str:
    text = " ".join(str(text).split())
    text = re.sub(r"\s*\(default %\(default\)s\)|;? default %\(default\)s", "", text)  # the value is beside it
    text = text.replace("%(default)s", "the value")
    return text.replace("%%", "%")


def _comments(parser) -> dict:
    """(table, key) -> help: the pipeline parser's, then the stage commands' (same dest)."""
    from .cli import _command_module
    comments = {}
    for table, command in _STAGE_COMMANDS.items():
        import argparse
        stage_parser = argparse.ArgumentParser(add_help=False)
        _command_module(command).configure(stage_parser)
        for action in stage_parser._actions:
            if action.help and action.option_strings:
                flag = action.option_strings[0]
                prefix = ("false is " if isinstance(action, argparse._StoreFalseAction) else
                          "true is " if isinstance(action, argparse._StoreTrueAction) else "")
                # Another command's flag: named with its command, not to be taken for the pipeline's.
                comments[(table, action.dest)] = _one_line(f"{prefix}'{command} {flag}': {action.help}")
    if parser is not None:
        for action in parser._actions:
            if action.dest in CLI_KEYS and action.help:
                table, key, negated = CLI_KEYS[action.dest]
                flag = action.option_strings[0]
                comments[(table, key)] = _one_line(f"false is {flag}: {action.help}" if negated
                                                   else f"{flag}: {action.help}")
    return comments


def _field_comment(cls, key) -> str:
    """The field's trailing (or preceding) comment in its class's source, or its entry in
    the class docstring (``key: text``)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        source = ""
    lines = source.splitlines()
    for index, line in enumerate(lines):
        if re.match(rf"^\s+{re.escape(key)}\s*:", line) and "=" in line:
            if "#" in line:
                return _one_line(line.split("#", 1)[1])
            above = []
            for previous in reversed(lines[:index]):
                if not previous.strip().startswith("#"):
                    break
                above.insert(0, previous.strip().lstrip("#").strip())
            if above:
                return _first_sentence(" ".join(above))
            break
    entry = re.search(rf"^\s*{re.escape(key)}:\s*(.+?)(?:\n\s*\n|\n\s*\w+:|\Z)", cls.__doc__ or "",
                      re.MULTILINE | re.DOTALL)
    return _first_sentence(entry.group(1)) if entry else ""


def _first_sentence(text: str) -> str:
    return re.split(r"(?<=[^.]\.)\s+(?=[A-Z])", _one_line(text), maxsplit=1)[0].rstrip(".")


# --- the command line ----------------------------------------------------------------------

class _Unset:
    """A default argparse keeps as it is, so the pipeline can tell an option given on the
    command line (which overrides the config) from one left at its default."""

    def __init__(self, value):
        self.value = value

    def __str__(self):
        return str(self.value)

    __repr__ = __str__


def track_given(parser) -> None:
    """Mark the defaults of the pipeline's options (see :func:`given_settings`)."""
    for action in parser._actions:
        if action.dest in CLI_KEYS or action.dest == "sparse_quality":
            action.default = _Unset(action.default)
    parser.set_defaults(_pipeline_parser=parser)  # write_config takes its help from it


def given_settings(args) -> dict:
    """{table: {key: value}} of the options given on the command line; every tracked
    option of ``args`` gets its plain value back."""
    from .reconstruct.sfm import SPARSE_QUALITIES
    given = {}
    for dest in (*CLI_KEYS, "sparse_quality"):
        value = getattr(args, dest, None)
        if isinstance(value, _Unset):
            setattr(args, dest, value.value)
            continue
        if dest == "sparse_quality":
            given.setdefault("reconstruct", {}).update(
                {key: SPARSE_QUALITIES[value][key] for key in SPARSE_QUALITY_KEYS})
            continue
        table, key, negated = CLI_KEYS[dest]
        given.setdefault(table, {})[key] = (not value) if negated else value
    return given


def settings_from_args(args) -> dict:
    """The pipeline's settings for these parsed arguments: defaults, then ``--config``, then
    the options given on the command line."""
    settings = defaults()
    if getattr(args, "config", None):
        settings = merge(settings, read_config(args.config))
    return merge(settings, given_settings(args))


def options_from_settings(settings: dict):
    """The :class:`uw_addon.pipeline.PipelineOptions` these settings describe."""
    from .dense.stage import DenseOptions
    from .enhance.options import EnhanceOptions
    from .pipeline import PipelineOptions
    from .reconstruct.reproj_filter import FilterOptions
    from .reconstruct.sfm import ReconstructOptions
    from .recolour.options import RecolourOptions
    from .surface.build import SurfaceOptions
    from .surface.meshing import MeshOptions
    from .surface.texture import TextureOptions
    from .blender.web import WebOptions
    from .trim import TrimOptions
    s = merge(defaults(), settings)
    s["pipeline"].pop("from_stage", None)
    s["pipeline"].pop("until_stage", None)
    pipeline = s["pipeline"]
    surface = SurfaceOptions(mesh=MeshOptions(**s["mesh"]), texture=TextureOptions(**s["texture"]),
                             trim=TrimOptions(**s["trim"]) if pipeline["trim"] else None,
                             use_dense=pipeline["dense"], **s["surface"])
    return PipelineOptions(
        **pipeline, mesh_depth=surface.mesh.depth, page_size=surface.texture.page_size,
        max_pages=surface.texture.max_pages,
        enhance_options=EnhanceOptions(**s["enhance"]),
        reconstruct_options=ReconstructOptions(**s["reconstruct"], filter=FilterOptions(**s["reconstruct.filter"])),
        dense_options=DenseOptions(**s["dense"]), surface_options=surface,
        recolour_options=RecolourOptions(**s["recolour"]), web_options=WebOptions(**s["web"]))
