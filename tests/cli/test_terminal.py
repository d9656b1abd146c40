"""Progress on a terminal: one bar redrawn in place with the stage, the item, the
percentage and an ETA; plain lines when stderr is not a terminal; the machine lines as
they were."""

import io
import re

from tests.helpers import ROOT, last_json, run_cli, run_cli_on_terminal
from uw_addon.progress import Progress, StderrReporter, eta_seconds, format_duration

PHOTOS = sorted((ROOT / "samples" / "pool" / "images").glob("*.jpg"))[:2]


def test_eta_is_the_rate_of_the_overall_fraction_once_it_means_something():
    # 1% a second: 70 s left at 30%.
    steady = [(t, 0.01 * t) for t in range(31)]
    assert abs(eta_seconds(steady) - 70.0) < 1e-9
    # Not before 5 s, nor before 2% of the bar, however fast it went.
    assert eta_seconds([(0.0, 0.0), (4.0, 0.5)]) is None
    assert eta_seconds([(0.0, 0.0), (60.0, 0.015)]) is None
    assert eta_seconds([]) is None and eta_seconds([(3.0, 0.2)]) is None
    # The rate of the last two minutes: a slow start (resumed stages, a long first step)
    # no longer counts once the bar moves faster.
    history = [(0.0, 0.0), (600.0, 0.1)] + [(600.0 + t, 0.1 + 0.005 * t) for t in range(1, 121)]
    assert abs(eta_seconds(history) - (1 - 0.7) / 0.005) < 1e-6
    # A long quiet step that began before the window counts for its time: 5 minutes for 2%,
    # then 3% in 3 s, is 5% in 303 s, not 3% in 3 s.
    quiet = [(0.0, 0.5), (300.0, 0.52), (301.0, 0.53), (302.0, 0.54), (303.0, 0.55)]
    assert abs(eta_seconds(quiet) - 0.45 * 303 / 0.05) < 1e-6
    # A resumed run leaps over its skipped stages (70% at once): the rate is that of the work
    # done since, 0.5% a second, not 70% in 10 s.
    resumed = [(0.0, 0.0), (0.1, 0.7)] + [(0.1 + t, 0.7 + 0.005 * t) for t in range(1, 11)]
    assert abs(eta_seconds(resumed) - 0.25 / 0.005) < 1.0
    # Done: nothing left.
    assert eta_seconds([(0.0, 0.0), (10.0, 1.0)]) == 0.0
    assert [format_duration(s) for s in (None, 42, 187, 3725)] == ["--", "42s", "3m 07s", "1h 02m"]


def test_bar_is_redrawn_in_place_with_stage_item_percentage_and_eta(monkeypatch):
    monkeypatch.setenv("COLUMNS", "90")
    now = [0.0]
    screen = io.StringIO()  # no terminal of its own: the width comes from COLUMNS
    reporter = StderrReporter(stream=screen, tty=True, interval=0.0, stage="pipeline", clock=lambda: now[0])
    progress = Progress(reporter, on_stage=reporter.set_stage)
    enhance, reconstruct = progress.sub(0.0, 0.1, stage="enhance"), progress.sub(0.1, 1.0, stage="reconstruct")
    now[0] = 1.0
    enhance.update(0.5, "photo 1/2")
    now[0] = 10.0
    enhance.update(1.0, "photo 2/2")       # 10% in 10 s: 90 s left
    now[0] = 20.0
    reconstruct.sub(0.0, 0.5).update(0.2, "SIFT features: photo 3/20")  # 19% in 20 s
    reporter.write("uw_addon pipeline: warning: a photo is blurred\n")  # the log, above the bar
    print("registered 20/20", file=reporter.above_bar())  # a command's own line (sys.stderr)
    reporter.close()
    text = screen.getvalue()
    draws = text.split("\r")
    assert text.startswith("\renhance ") and text.endswith("\n")
    assert text[:-1].count("\n") == 2  # redrawn in place, but for the two lines of text
    assert all(len(draw.replace("\x1b[K", "").rstrip("\n")) <= 89 for draw in draws)  # the width, less one column
    assert re.search(r"enhance +\[#+-+\] +5\.0% +ETA -- +photo 1/2\x1b\[K", draws[1])
    assert re.search(r"enhance +\[#+-+\] +10\.0% +ETA 1m 30s +photo 2/2", draws[2])
    bar = f"reconstruct  \\[#+-+\\]  19.0%  ETA {re.escape(format_duration(20 * 0.81 / 0.19))} +SIFT features"
    assert re.search(bar, draws[3])
    # The warning clears the bar's line, takes a line of its own, and the bar comes back under it.
    assert draws[4] == "\x1b[Kuw_addon pipeline: warning: a photo is blurred\n" and re.match(bar, draws[5])
    assert draws[6] == "\x1b[Kregistered 20/20\n" and re.match(bar, draws[7]) and len(draws) == 8


def test_enhance_on_a_terminal_draws_one_bar_and_keeps_stdout_for_the_json(tmp_path):
    code, stdout, terminal = run_cli_on_terminal("enhance", *PHOTOS, "--out", tmp_path / "out", "--json",
                                                 columns=100)
    assert code == 0, terminal
    assert last_json(stdout)["processed"] and "\r" not in stdout and "ETA" not in stdout
    draws = [draw.replace("\x1b[K", "") for draw in terminal.split("\r") if draw.strip()]
    # One line, drawn again for each photo: the stage, the bar, the percentage, the ETA, the photo.
    assert terminal.count("\n") == 1 and terminal.endswith("\r\n")
    assert len(draws) >= 3 and all(draw.startswith("enhance ") for draw in draws)
    assert all(len(draw) <= 99 for draw in draws)
    assert re.search(r"\[#+-+\]  50\.0%  ETA --  +1/2 frame_00_03_29", terminal)
    assert re.search(r"\[#{30}\] 100\.0%  ETA --  +2/2 frame_00_03_30", draws[-1])  # 2 photos: too soon for an ETA


def test_a_commands_own_lines_on_stderr_go_above_the_bar(tmp_path):
    import shutil
    (tmp_path / "original").mkdir()
    for photo in PHOTOS:
        shutil.copy(photo, tmp_path / "original")
    assert run_cli("enhance", *PHOTOS, "--out", tmp_path / "enhanced").returncode == 0
    # eval-features prints its table on stderr (print(..., file=sys.stderr)) under --json.
    code, stdout, terminal = run_cli_on_terminal("eval-features", tmp_path / "original", tmp_path / "enhanced",
                                                 "--no-quality", "--max-size", "640", "--json")
    assert code == 0, terminal
    assert last_json(stdout)["images"] and "\r" not in stdout  # stdout: the JSON alone
    bar = r"\reval-features \[#{30}\] 100\.0%  ETA [^\r\n]*\x1b\[K"
    # The bar's line is cleared, the table takes lines of its own, and the bar comes back under it.
    assert re.search(bar + r"\r\x1b\[Kimage +kp orig +kp enh[^\r]*\r\n", terminal)
    assert re.search(r"\r\nkeypoint_ratio: [\d.]+\r\n" + bar + r"\r\n$", terminal)  # its last line


def test_plain_lines_when_stderr_is_not_a_terminal_and_machine_lines_even_when_it_is(tmp_path):
    plain = run_cli("enhance", *PHOTOS, "--out", tmp_path / "plain")
    assert plain.returncode == 0, plain.stderr
    assert "\r" not in plain.stderr and "\x1b" not in plain.stderr and "ETA" not in plain.stderr
    assert "[ 50.0%] 1/2 frame_00_03_29.000.jpg\n" in plain.stderr
    assert plain.stderr.rstrip("\n").splitlines()[-1] == "[100.0%] 2/2 frame_00_03_30.000.jpg"
    code, _, terminal = run_cli_on_terminal("enhance", *PHOTOS, "--out", tmp_path / "machine", "--progress-lines")
    assert code == 0, terminal
    lines = terminal.replace("\r\n", "\n").splitlines()
    assert "PROGRESS 0.5000 1/2 frame_00_03_29.000.jpg" in lines and "\r" not in terminal.replace("\r\n", "")
    assert all(line.startswith("PROGRESS ") for line in lines)


def test_a_line_written_in_pieces_is_not_overdrawn_by_the_bar(monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    screen = io.StringIO()
    reporter = StderrReporter(stream=screen, tty=True, interval=0.0, stage="reconstruct", clock=lambda: 0.0)
    reporter(0.1, "matching")
    above = reporter.above_bar()
    above.write("filter round 1: ")
    reporter(0.2, "bundle adjustment")  # from a worker thread, between the two pieces
    above.write("removed 15 points\n")
    reporter.close()
    draws = screen.getvalue().split("\r")
    assert draws[2] == "\x1b[Kfilter round 1: removed 15 points\n"
    assert re.match(r"reconstruct +\[[#-]+\]  20\.0%  ETA -- +bundle adjustment\x1b\[K\n$", draws[3])
    assert len(draws) == 4
