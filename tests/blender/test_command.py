"""``blender --command uw_photogrammetry <stage> ...`` (bpy.utils.register_cli_command).

The PyPI bpy module is Blender without its ``blender`` executable: it parses no command line,
so ``--command`` itself cannot be given here. What ``--command ID ARGS`` does after parsing is
one call, ``BKE_blender_cli_command_exec(context, ID, argc, argv)``, whose exit status Blender
exits with; the module holds that function (and ``BKE_blender_cli_command_print_help``, the
listing of ``--command help``) as local symbols, not exported. The test finds them in the
module's ELF symbol table and calls them with ctypes, in a child process (a wrong address
would crash it, not pytest): Blender's own dispatch runs the command the extension registered.
Linux only (/proc/self/maps, ELF); skipped where the module has no symbol table.
"""

import json
import mmap
import struct
import subprocess
import sys
import textwrap

import pytest

from tests.helpers import ROOT, python_env

EXEC = b"_Z28BKE_blender_cli_command_execP8bContextPKciPS2_"  # (bContext *, const char *, int, const char **)
HELP = b"_Z34BKE_blender_cli_command_print_helpv"


def local_symbols(path, names) -> dict:
    """{name: st_value} of ``names`` in the ELF64 file's .symtab (none found: {})."""
    with open(path, "rb") as file, mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ) as elf:
        if elf[:5] != b"\x7fELF\x02":
            return {}
        section_offset, = struct.unpack_from("<Q", elf, 0x28)
        entry_size, count = struct.unpack_from("<HH", elf, 0x3A)
        sections = [struct.unpack_from("<IIQQQQIIQQ", elf, section_offset + i * entry_size) for i in range(count)]
        found = {}
        for _, kind, _, _, offset, size, link, _, _, symbol_size in sections:
            if kind != 2:  # SHT_SYMTAB
                continue
            strings = sections[link][4]
            for start in range(offset, offset + size, symbol_size):
                name_offset, = struct.unpack_from("<I", elf, start)
                end = elf.find(b"\0", strings + name_offset)
                name = elf[strings + name_offset:end]
                if name in names:
                    found[name] = struct.unpack_from("<Q", elf, start + 8)[0]
        return found


def first_load_address(path) -> int:
    """The virtual address of the ELF file's first PT_LOAD segment (where offset 0 maps)."""
    with open(path, "rb") as file:
        header = file.read(64)
        program_offset, = struct.unpack_from("<Q", header, 0x20)
        entry_size, count = struct.unpack_from("<HH", header, 0x36)
        file.seek(program_offset)
        table = file.read(entry_size * count)
    for i in range(count):
        kind, _, offset, address = struct.unpack_from("<IIQQ", table, i * entry_size)
        if kind == 1:
            return address - offset
    raise ValueError("no PT_LOAD segment")


CHILD = textwrap.dedent("""
    import ctypes, json, sys
    from tests.helpers import load_extension
    import bpy
    so = {so!r}
    base = next(int(line.split()[0].split("-")[0], 16) for line in open("/proc/self/maps")
                if line.split()[-1] == so and int(line.split()[2], 16) == 0) - {load}
    run = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int,
                           ctypes.POINTER(ctypes.c_char_p))(base + {exec_})
    listing = ctypes.CFUNCTYPE(None)(base + {help_})

    def command(*argv):
        args = (ctypes.c_char_p * len(argv))(*[a.encode() for a in argv])
        code = run(bpy.context.as_pointer(), b"uw_photogrammetry", len(argv), args)
        print("EXIT", json.dumps(argv), code, file=sys.stderr, flush=True)

    extension = load_extension()
    listing()
    for argv in json.loads(sys.argv[1]):
        command(*argv)
    extension.unregister()
    print("UNREGISTERED", file=sys.stderr, flush=True)
    command("--version")
""")


@pytest.fixture(scope="module")
def blender_command():
    """``command(*argvs) -> (stdout, stderr, {argv: exit status})``: each argv run through
    Blender's --command dispatch in one child process, then once more after unregister()."""
    import bpy  # noqa: F401  (loads the module whose file the maps then name)
    so = next(line.split()[-1] for line in open("/proc/self/maps") if line.rstrip().endswith("/bpy/__init__.so"))
    symbols = local_symbols(so, {EXEC, HELP})
    if set(symbols) != {EXEC, HELP}:
        pytest.skip(f"{so} has no symbol table with Blender's command dispatch")
    script = CHILD.format(so=so, load=first_load_address(so),
                          exec_=symbols[EXEC], help_=symbols[HELP])

    def command(*argvs):
        result = subprocess.run([sys.executable, "-c", script, json.dumps(argvs)], capture_output=True, text=True,
                                env=python_env(), cwd=ROOT, timeout=300)
        assert result.returncode == 0, result.stderr[-3000:]
        codes = {}
        for line in result.stderr.splitlines():
            if line.startswith("EXIT "):
                argv, code = line[5:].rsplit(" ", 1)
                codes.setdefault(tuple(json.loads(argv)), []).append(int(code))
        return result.stdout, result.stderr, codes

    return command


def test_blender_runs_the_registered_command_with_the_cli(blender_command, tmp_path):
    toml = tmp_path / "run.toml"
    model = synthetic_model(tmp_path / "model")
    blend = tmp_path / "model.blend"
    stdout, stderr, codes = blender_command(
        ["pipeline", "--no-trim", "--mesh-depth", "7", "--write-config", str(toml)],
        ["import", str(model), "--blend", str(blend)],  # a stage on Blender data, in Blender's own process
        ["pipeline", "--bogus"],
        ["enhance", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    assert "uw_photogrammetry" in stdout.split("Blender Command Listing:")[1]  # what `--command help` lists
    assert codes[("pipeline", "--no-trim", "--mesh-depth", "7", "--write-config", str(toml))] == [0]
    text = toml.read_text()
    assert "trim = false" in text and "depth = 7" in text
    assert codes[("import", str(model), "--blend", str(blend))] == [0] and blend.is_file()
    # A usage error and a failing stage: their exit status, and Blender goes on to the next command.
    assert codes[("pipeline", "--bogus")] == [2]
    assert "blender --command uw_photogrammetry: error: unrecognized arguments: --bogus" in stderr, stderr
    assert codes[("enhance", str(tmp_path / "missing"), "--out", str(tmp_path / "out"))] == [1]
    # unregister() removes it: Blender no longer knows the command.
    after = stderr.split("UNREGISTERED", 1)[1]
    assert 'Unrecognized command: "uw_photogrammetry"' in after and codes[("--version",)] == [1]


def synthetic_model(folder):
    from uw_addon import deps
    pycolmap = deps.pycolmap()
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 3, 100
    folder.mkdir()
    pycolmap.synthesize_dataset(options).write_binary(str(folder))
    return folder


def test_the_command_returns_argparse_exits_as_its_status(extension, capsys):
    from uw_photogrammetry.operators import command
    assert command.execute(["--help"]) == 0
    assert "usage: blender --command uw_photogrammetry" in capsys.readouterr().out
    assert command.execute(["reconstruct"]) == 2  # its IMAGES missing
    assert "usage: blender --command uw_photogrammetry reconstruct" in capsys.readouterr().err
