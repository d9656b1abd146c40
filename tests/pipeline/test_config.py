"""One TOML file for every stage's options: ``pipeline --write-config`` / ``--config``."""

import tomllib

import pytest

from tests.helpers import run_cli
from uw_addon.commands.pipeline import settings_from_args
from uw_addon.pipeline import config
from uw_addon.cli import build_parser


def options_for(*argv):
    args = build_parser().parse_args(["pipeline", *map(str, argv)])
    return config.options_from_settings(settings_from_args(args))


def test_write_config_then_config_gives_the_same_options(tmp_path):
    toml = tmp_path / "run.toml"
    given = ("--dense-quality", "low", "--mesh-depth", "7", "--no-trim", "--pages", "2",
             "--sparse-quality", "colmap", "--matcher", "sequential")
    result = run_cli("pipeline", *given, "--write-config", toml, "--json", timeout=120)
    assert result.returncode == 0, result.stderr
    assert options_for("--config", toml) == options_for(*given)
    assert options_for("--config", toml) != options_for()  # the file changed something
    # Every option of every stage is in the file, each with a comment or marked unset.
    written = tomllib.loads(toml.read_text())
    for table, values in config.defaults().items():
        section = written
        for part in table.split("."):
            section = section[part]
        assert {key for key in values if values[key] is not None} <= set(section), table
    lines = [line for line in toml.read_text().splitlines() if "=" in line and not line.startswith("#")]
    assert sum("#" in line for line in lines) >= 0.9 * len(lines)


def test_command_line_overrides_the_config(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('[mesh]\ndepth = 6\n[dense]\nquality = "low"\n[pipeline]\ntrim = false\n')
    options = options_for("--config", toml, "--mesh-depth", "8")
    assert options.surface_options.mesh.depth == 8 and options.dense_options.quality == "low"
    assert options.trim is False and options.surface_options.trim is None
    assert options_for("--config", toml, "--mesh-depth", "9").surface_options.mesh.depth == 9  # = the default


@pytest.mark.parametrize("text, named", [
    ('[mesh]\npoint_weight = 1.0\ndpeth = 7\n', ":3: unknown key in [mesh] 'dpeth' (did you mean 'depth'?)"),
    ('[pipeline]\ntrim = true\n\n[mehs]\ndepth = 7\n', ":4: unknown table '[mehs]' (did you mean '[mesh]'?)"),
    ('[texture]\npage_size = "big"\n', ':2: [texture] page_size must be an integer, not "big"'),
    ('[pipeline]\ntrim = 1\n', ":2: [pipeline] trim must be true/false, not 1"),
    ('[mesh]\ndepth = \n', "not valid TOML"),
])
def test_a_bad_config_is_refused_naming_the_key_and_line(tmp_path, text, named):
    toml = tmp_path / "bad.toml"
    toml.write_text(text)
    result = run_cli("pipeline", tmp_path, "--out", tmp_path / "out", "--config", toml, timeout=120)
    assert result.returncode == 1
    assert f"{toml}{named}" in result.stderr or (named == "not valid TOML" and named in result.stderr), result.stderr
    assert not (tmp_path / "out").exists()


def test_a_shading_no_material_has_is_refused_before_any_stage(tmp_path):
    """A config's shading is a string to TOML; one the Blender stage does not know is refused at
    the start, not after hours of work in the last stage."""
    from tests.helpers import ROOT
    cfg = tmp_path / "run.toml"
    cfg.write_text('[pipeline]\nshading = "flat"\n')
    out = tmp_path / "out"
    result = run_cli("pipeline", ROOT / "samples" / "pool" / "images", "--out", out, "--config", cfg, timeout=60)
    assert result.returncode == 1 and "shading 'flat'" in result.stderr, result.stderr[-2000:]
    assert not out.exists()


def test_a_byte_order_mark_and_an_array_of_tables_are_read_or_named(tmp_path):
    """A file saved with a UTF-8 byte-order mark reads as the same config; ``[[pipeline]]`` (an array
    of tables) is refused with its own message, naming the file and line."""
    marked = tmp_path / "marked.toml"
    marked.write_bytes("\ufeff[texture]\npage_size = 2048\n".encode("utf-8"))
    assert config.read_config(marked) == {"texture": {"page_size": 2048}}
    array = tmp_path / "array.toml"
    array.write_text("# run\n[[pipeline]]\ntrim = false\n", encoding="utf-8")
    try:
        config.read_config(array)
    except config.ConfigError as error:
        assert f"{array}:2: [[pipeline]] is an array of tables; the config has one [pipeline]" == str(error)
    else:
        raise AssertionError("[[pipeline]] was read")
