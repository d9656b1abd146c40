"""The pipeline's report page (uw_addon/report.py) and the viewpoint its stills are rendered from."""

from html.parser import HTMLParser
from pathlib import Path

import numpy as np

from uw_addon.geometry.camera import Camera, between, intrinsics, neighbouring_pair
from uw_addon.pipeline.report import build_html, write_report
from uw_addon.pipeline.stages import STAGE_NAMES


class Page(HTMLParser):
    """The sections' ids, the images' sources and the text, as a browser would read them."""

    def __init__(self, text):
        super().__init__()
        self.sections, self.images, self.tags, self.text = [], [], [], []
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.tags.append(tag)
        if tag == "section":
            self.sections.append(attrs.get("id"))
        if tag == "img":
            self.images.append(attrs["src"])

    def handle_data(self, data):
        self.text.append(data)


STAGES = [name for name in STAGE_NAMES if name != "web"]


def a_run(tmp_path):
    """An output folder as the pipeline leaves it halfway: enhance ran, reconstruct was skipped as
    up to date, surface is running; pictures for two stages, one of the Blender stage's."""
    out = tmp_path / "out folder & <co>"
    (out / "report").mkdir(parents=True)
    for name in ("enhance_a.png", "enhance_b.png", "top_view.png", "render_trimmed.png"):
        (out / "report" / name).write_bytes(b"\x89PNG")
    summary = {"images": "/photos/<b>dive</b>", "out": str(out), "skipped": ["reconstruct"],
               "steps": {"enhance": {"processed": 2, "failed": [{"error": "<script>alert(1)</script>"}],
                                     "seconds": 1.25},
                         "reconstruct": {"registered": 2, "rms_after": 0.123456, "seconds": 30.0},
                         "dense": {"method": "cpu & <maps>", "nested": {"depth": 3}}}}
    return out, summary


def test_every_stage_has_its_section_with_escaped_figures_and_pictures_that_exist(tmp_path):
    out, summary = a_run(tmp_path)
    page_path = write_report(out, summary, STAGES, {"surface": ["no Blender: <none>"]}, running="surface")
    text = page_path.read_text()
    page = Page(text)
    assert page.sections == [f"stage-{name}" for name in STAGES]
    assert "script" not in page.tags and "b" not in page.tags  # the run's text is text, not markup
    words = " ".join(page.text)
    assert "<script>alert(1)</script>" in words and "/photos/<b>dive</b>" in words and "cpu & <maps>" in words
    assert "nested / depth" in words and "0.1235" in words and "in 1.25 s" in words
    assert "no Blender: <none>" in words and "it took 30 s when it ran" in words
    assert "up to date, skipped" in words and "running" in words and "not run yet" in words
    # Pictures: relative to the page, there, in their stage's section; a missing one is named. The
    # blender stage has not run in this run: its picture is the last run's, and not shown.
    assert sorted(page.images) == ["report/enhance_a.png", "report/enhance_b.png", "report/top_view.png"]
    assert all(not Path(src).is_absolute() and "://" not in src and (out / src).is_file() for src in page.images)
    enhance = text[text.index('id="stage-enhance"'):text.index('id="stage-reconstruct"')]
    assert "report/enhance_a.png" in enhance and "report/top_view.png" not in enhance
    assert "no picture" not in text[text.index('id="stage-blender"'):]  # not run yet: nothing is missing
    summary["steps"]["blender"] = {"cameras": 2}
    text = write_report(out, summary, STAGES).read_text()
    blender = text[text.index('id="stage-blender"'):]
    assert "no picture: before trimming" in blender and "report/render_trimmed.png" in blender
    assert not list(out.glob(".*.part*"))  # written through a temporary file


def test_picture_names_with_url_characters_are_linked_encoded(tmp_path):
    out = tmp_path / "out"
    (out / "report").mkdir(parents=True)
    (out / "report" / "enhance_dive #3 ?50%.png").write_bytes(b"\x89PNG")
    page = Page(write_report(out, {"steps": {"enhance": {"processed": 1}}}, ["enhance"]).read_text())
    assert page.images == ["report/enhance_dive%20%233%20%3F50%25.png"]
    from urllib.parse import unquote
    assert (out / unquote(page.images[0])).is_file()


def test_a_failed_stage_says_so():
    text = build_html({"steps": {"enhance": {"processed": 1}}}, ["enhance", "reconstruct"], {}, failed="reconstruct")
    reconstruct = text[text.index('id="stage-reconstruct"'):]
    assert 'class="state failed"' in reconstruct and "failed in reconstruct" in text


def camera(name, centre, yaw_degrees):
    angle = np.radians(yaw_degrees)
    rotation = np.array([[np.cos(angle), 0, -np.sin(angle)], [0, 1, 0], [np.sin(angle), 0, np.cos(angle)]])
    return Camera(intrinsics(500, 500, 320, 240), rotation, -rotation @ np.asarray(centre, float), 640, 480, name)


def test_the_view_between_two_photos_is_halfway_in_place_and_turn():
    a, b = camera("a", [0, 0, 0], 0), camera("b", [2, 0, 4], 60)
    view = between(a, b)
    assert np.allclose(view.centre, [1, 0, 2])
    turn = np.degrees(np.arccos((np.trace(view.R @ a.R.T) - 1) / 2))
    assert np.isclose(turn, 30.0)
    assert np.allclose(view.R @ view.R.T, np.eye(3)) and view.width == 640
    # The middle photo by name and its nearest neighbour by centre, whatever the list's order.
    cameras = [camera("f3", [10, 0, 0], 0), camera("f1", [0, 0, 0], 0), camera("f2", [1, 0, 0], 0),
               camera("f4", [1.5, 0, 0], 0)]
    first, second = neighbouring_pair(cameras)
    assert (first.name, second.name) == ("f3", "f4")


def test_a_stage_run_again_loses_its_last_pictures_and_a_killed_writes_leftovers(tmp_path):
    from uw_addon.pipeline.report import remove_stage_pictures
    folder = tmp_path / "report"
    folder.mkdir()
    names = ["enhance_a.png", "top_view.png", "render_trimmed.png", ".render_trimmed.ab12cd34.part.png"]
    for name in names:
        (folder / name).write_bytes(b"x")
    remove_stage_pictures(tmp_path, "blender")
    assert sorted(p.name for p in folder.iterdir()) == ["enhance_a.png", "top_view.png"]
