"""The option registry: every surface derived from it (command line, config, Blender properties,
docs/options.md) agrees with it, and a value the registry refuses is refused everywhere, before
any stage runs."""

import argparse
import dataclasses
import hashlib
import math
import types

import pytest
from tests.helpers import ROOT, run_cli

from uw_addon.cli import build_parser
from uw_addon.enhance.options import EnhanceOptions
from uw_addon.options import Option, OptionError, check, declared, validate
from uw_addon.pipeline import config


def _bad_values(d):
    """(value, what) pairs the registry must refuse for the option ``d``, as TOML values."""
    o = d.option
    bad = []
    if o.values:
        bad.append(("no-such-choice", "choice"))
    if int in d.kinds or float in d.kinds:
        if o.low is not None:
            bad.append((o.low - 1, "below"))
        if o.high is not None:
            bad.append((o.high + 1, "above"))
    if float in d.kinds:
        bad += [(math.nan, "nan"), (math.inf, "inf")]
    if bool in d.kinds:
        bad.append((1, "type"))
    elif int in d.kinds or float in d.kinds:
        bad.append(("text", "type"))
    return bad


def _toml(value) -> str:
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    if isinstance(value, float) and math.isinf(value):
        return "inf"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


CASES = [(table, key, value, what) for table, _, _ in config.SECTIONS for key, d in config.keys(table).items()
         for value, what in _bad_values(d)]


def test_every_option_of_every_stage_has_a_refusal_case():
    """The table below covers every option that has a range, choices or a number type."""
    covered = {(table, key) for table, key, _, _ in CASES}
    for table, _, _ in config.SECTIONS:
        for key, d in config.keys(table).items():
            if d.option.values or d.option.low is not None or d.option.high is not None or float in d.kinds:
                assert (table, key) in covered, (table, key)
    assert len(CASES) > 100


@pytest.mark.parametrize("table,key,value,what", CASES, ids=[f"{t}.{k}-{w}" for t, k, _, w in CASES])
def test_a_bad_config_value_is_refused_with_file_line_and_key(tmp_path, table, key, value, what):
    toml = tmp_path / "bad.toml"
    toml.write_text(f"# a comment\n[{table}]\n{key} = {_toml(value)}\n", encoding="utf-8")
    with pytest.raises(config.ConfigError) as refused:
        config.read_config(toml)
    assert f"{toml}:3: [{table}] {key}" in str(refused.value)


def _tree_digest(folder):
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(folder)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


@pytest.mark.parametrize("line", ['[dense]\nquality = "ultra"', "[texture]\npage_size = -1", "[mesh]\ndepth = -1",
                                  "[texture]\nmax_pages = 0", "[recolour]\nstrength = nan",
                                  "[web]\nmax_faces = -5", "[web]\npage_size = 0", "[web]\ndraco_level = 99",
                                  "[web]\njpeg_quality = 1000"])
def test_a_bad_config_leaves_a_finished_output_folder_as_it_was(tmp_path, line):
    """The cases that once deleted a finished model before failing: refused before any stage."""
    out = tmp_path / "out"
    (out / "workspace" / "textured").mkdir(parents=True)
    (out / "model.blend").write_bytes(b"BLENDER-v500 a finished model")
    (out / "workspace" / "textured" / "textured.1001.png").write_bytes(b"a page")
    (out / "stage_records").mkdir()
    (out / "stage_records" / "surface.json").write_text("{}")
    before = _tree_digest(out)
    toml = tmp_path / "run.toml"
    toml.write_text(line + "\n", encoding="utf-8")
    result = run_cli("pipeline", ROOT / "samples" / "pool" / "images", "--out", out, "--config", toml, timeout=120)
    assert result.returncode == 1
    key = line.split("\n")[1].split(" =")[0]
    assert f"{toml}:2: {line.splitlines()[0]} {key}" in result.stderr
    assert _tree_digest(out) == before


def test_the_command_line_refuses_what_the_registry_refuses():
    parser = build_parser()
    for argv in (["enhance", "x", "--out", "o", "--tile", "0"], ["enhance", "x", "--out", "o", "--clip-limit", "nan"],
                 ["pipeline", "--page-size", "10"], ["pipeline", "--dense-quality", "ultra"],
                 ["recolour", "--strength", "inf"], ["reconstruct", "p", "--workspace", "w", "--max-reproj-error", "-1"]):
        with pytest.raises(SystemExit):
            parser.parse_args(argv)


def test_validate_names_the_dotted_key():
    from uw_addon.pipeline.stages import PipelineOptions
    options = PipelineOptions()
    options.surface_options.texture.page_size = 10
    with pytest.raises(OptionError, match=r"surface_options\.texture\.page_size 10 is out of range"):
        validate(options)


def _with_range(monkeypatch, cls, name, **changes):
    field = cls.__dataclass_fields__[name]
    option = dataclasses.replace(field.metadata["option"], **changes)
    monkeypatch.setattr(field, "metadata", types.MappingProxyType({"option": option}))


def test_a_range_changed_in_the_registry_changes_argparse_blender_and_the_config(monkeypatch, tmp_path, extension):
    from uw_photogrammetry.operators.arguments import option_properties
    parse = lambda *argv: build_parser().parse_args(["enhance", "x", "--out", "o", *argv])  # noqa: E731
    toml = tmp_path / "run.toml"
    toml.write_text("[enhance]\ntile = 100\n")
    # Before: 100 tiles are allowed everywhere.
    assert parse("--tile", "100").tile == 100
    assert option_properties(EnhanceOptions, ("tile",))["tile"].keywords["max"] == 256
    assert config.read_config(toml) == {"enhance": {"tile": 100}}
    _with_range(monkeypatch, EnhanceOptions, "tile", high=64)
    with pytest.raises(SystemExit):
        parse("--tile", "100")
    assert option_properties(EnhanceOptions, ("tile",))["tile"].keywords["max"] == 64
    with pytest.raises(config.ConfigError, match=r"run.toml:2: \[enhance\] tile 100 is out of range: must be 1..64"):
        config.read_config(toml)
    assert "(1..64)" in config.config_text(config.defaults())


def test_the_panel_properties_are_the_registry_options(extension):
    """Every option a panel shows has the registry's default, range, choices and help."""
    import bpy
    from uw_photogrammetry.operators import enhance, pipeline, recolour, reconstruct, trim
    groups = [(bpy.types.Scene.bl_rna.properties["uw"].fixed_type.properties[name].fixed_type, cls, names, rename)
              for name, cls, names, rename in (
                  ("enhance", EnhanceOptions, enhance.PANEL_OPTIONS, {}),
                  ("recolour", recolour.RecolourOptions, recolour.PANEL_OPTIONS, {}),
                  ("trim", trim.TrimOptions, trim.PANEL_OPTIONS, {}),
                  ("reconstruct", reconstruct.ReconstructOptions, reconstruct.PANEL_OPTIONS, {}),
                  ("reconstruct", reconstruct.FilterOptions, tuple(reconstruct.FILTER_OPTIONS),
                   reconstruct.FILTER_OPTIONS))]
    groups += [(bpy.types.Scene.bl_rna.properties["uw"].fixed_type.properties["pipeline"].fixed_type,
                config.SECTIONS_BY_TABLE[table], (name,), {name: key})
               for name, (table, key) in pipeline.CONFIG_KEYS.items()]
    checked = 0
    for rna, cls, names, rename in groups:
        fields = {d.name: d for d in declared(cls)}
        for name in names:
            d, prop = fields[rename.get(name, name)], rna.properties[name]
            assert prop.description.lower().startswith(d.option.help[:20].lower()), name
            if prop.type == "ENUM":
                items = [item.identifier for item in prop.enum_items]
                assert items == [str(v) for v in (d.option.values or [p[0] for p in d.option.presets])], name
                assert prop.default == str(d.default), name
            elif prop.type in ("INT", "FLOAT"):
                assert prop.default == pytest.approx(d.default / d.option.scale), name
                if d.option.low is not None:
                    assert prop.hard_min == pytest.approx(d.option.low / d.option.scale), name
                if d.option.high is not None:
                    assert prop.hard_max == pytest.approx(d.option.high / d.option.scale), name
            else:
                assert prop.default == d.default, name
            checked += 1
    assert checked >= 25


def test_the_stage_commands_offer_every_option_with_the_registry_default():
    from uw_addon.recolour.options import RecolourOptions
    from uw_addon.reconstruct.reproj_filter import FilterOptions
    from uw_addon.trim.cocoon import TrimOptions
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    for command, cls, prefix in (("enhance", EnhanceOptions, ""), ("recolour", RecolourOptions, ""),
                                 ("trim", TrimOptions, ""), ("reconstruct", FilterOptions, "filter.")):
        actions = {a.dest: a for a in sub[command]._actions}
        for d in declared(cls):
            action = actions[prefix + d.name]
            assert action.default == d.default, (command, d.name)
            assert d.option.help in action.help, (command, d.name)


def test_docs_options_md_is_the_registry():
    import importlib.util
    spec = importlib.util.spec_from_file_location("options_doc", ROOT / "tools" / "options_doc.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert (ROOT / "docs" / "options.md").read_text(encoding="utf-8") == module.text(), \
        "docs/options.md is out of date: python tools/options_doc.py"


def test_check_converts_and_refuses():
    d = next(d for d in declared(EnhanceOptions) if d.name == "clip_limit")
    assert check(d, 2, "k") == 2.0 and isinstance(check(d, 2, "k"), float)
    for bad in (True, "1", -0.5, 41.0, math.nan):
        with pytest.raises(OptionError):
            check(d, bad, "k")
    assert isinstance(d.option, Option)
