"""Resume: stage records in the output folder; a re-run skips what is up to date.

The first tests drive uw_addon.resume with stages that write plain files (fast); the
others run the real pipeline on six small photos, stop it with SIGKILL inside a stage
and check that the re-run ends with what an uninterrupted run made."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import ROOT, last_json, python_env, run_cli
from uw_addon.pipeline.resume import RECORDS, Resume, snapshot, source_stats
from uw_addon.pipeline.stages import STAGE_NAMES


# ------------------------------------------------------------------ the records themselves

def run_fake(out, photo, options=None, from_stage=None, rewrite_first=False):
    """Three stages: a -> a.txt, b -> b.txt; c -> c.txt and rewrites a.txt in place (as the
    recolouring rewrites the surface's pages). Returns the stages that ran."""
    options = options or {}
    stages = [(name, options.get(name, {"k": 1}), ()) for name in ("enhance", "reconstruct", "surface")]
    resume = Resume(out, stages, source_stats([photo]), from_stage)
    ran = []
    for name, _, _ in stages:
        if resume.skip(name):
            continue
        resume.start(name)
        (out / f"{name}.txt").write_text(f"{name} of {photo.read_text()}")
        if name == "surface" and rewrite_first:
            (out / "enhance.txt").write_text("rewritten by a later stage")
        resume.finish(name, {"stage": name})
        ran.append(name)
    return ran


@pytest.fixture
def fake(tmp_path):
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    out = tmp_path / "out"
    out.mkdir()
    assert run_fake(out, photo, rewrite_first=True) == ["enhance", "reconstruct", "surface"]
    return out, photo


def bump(path):
    stat = os.stat(path)
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))


def test_nothing_changed_runs_nothing_even_with_a_file_a_later_stage_rewrote(fake):
    out, photo = fake
    assert run_fake(out, photo, rewrite_first=True) == []
    assert sorted(p.name for p in (out / RECORDS).iterdir()) == ["enhance.json", "reconstruct.json", "surface.json"]


def test_touching_an_input_or_an_output_reruns_from_that_stage(tmp_path):
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    out = tmp_path / "out"
    out.mkdir()
    assert run_fake(out, photo) == ["enhance", "reconstruct", "surface"]
    bump(out / "reconstruct.txt")
    assert run_fake(out, photo) == ["reconstruct", "surface"]
    bump(photo)
    assert run_fake(out, photo) == ["enhance", "reconstruct", "surface"]
    (out / "surface.txt").unlink()
    assert run_fake(out, photo) == ["surface"]
    assert run_fake(out, photo) == []


def test_options_version_and_from(tmp_path, monkeypatch):
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    out = tmp_path / "out"
    out.mkdir()
    assert run_fake(out, photo) == ["enhance", "reconstruct", "surface"]
    assert run_fake(out, photo, {"reconstruct": {"k": 2}}) == ["reconstruct", "surface"]
    assert run_fake(out, photo, {"reconstruct": {"k": 2}}) == []
    assert run_fake(out, photo, {"reconstruct": {"k": 2}}, from_stage="surface") == ["surface"]
    assert run_fake(out, photo, {"reconstruct": {"k": 2}}, from_stage="enhance") == ["enhance", "reconstruct",
                                                                                    "surface"]
    import uw_addon.pipeline.resume
    monkeypatch.setattr(uw_addon.pipeline.resume, "__version__", "9.9")
    assert run_fake(out, photo, {"reconstruct": {"k": 2}}) == ["enhance", "reconstruct", "surface"]


def test_a_stage_that_rewrote_an_earlier_ones_file_reruns_it_too(fake):
    """surface rewrote enhance.txt: surface running again must start from enhance's own file,
    and a change the later stage did not make is still seen."""
    out, photo = fake
    assert run_fake(out, photo, {"surface": {"k": 2}}, rewrite_first=True) == ["enhance", "reconstruct", "surface"]
    (out / "enhance.txt").write_text("someone else's")
    assert run_fake(out, photo, {"surface": {"k": 2}}, rewrite_first=True) == ["enhance", "reconstruct", "surface"]


def test_a_killed_stage_has_no_record_and_its_leftovers_go(fake):
    out, photo = fake
    (out / RECORDS / "reconstruct.json").unlink()  # as after a kill before the record
    leftover = out / ".reconstruct.a1b2c3d4.part.txt"
    leftover.write_text("half")
    assert run_fake(out, photo, rewrite_first=True) == ["enhance", "reconstruct", "surface"]  # see above
    assert not leftover.exists()


def test_files_a_killed_stage_wrote_before_its_record_go_when_an_earlier_stage_runs_again(tmp_path):
    """The blender stage owns model.blend before it has a record: killed after saving it, the file
    goes when the surface stage runs again, so no .blend is left beside pages it was not made from."""
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    out = tmp_path / "out"
    out.mkdir()
    stages = [("surface", {"k": 1}, ()), ("blender", {}, ())]
    resume = Resume(out, stages, source_stats([photo]))
    resume.start("surface")
    (out / "pages.png").write_text("pages")
    resume.finish("surface", {})
    resume.start("blender")
    (out / "model.blend").write_text("a model of these pages")  # then killed: no record
    again = Resume(out, [("surface", {"k": 2}, ()), ("blender", {}, ())], source_stats([photo]))
    assert again.names[again.first] == "surface" and "no longer matches" in again.why
    again.start("surface")
    assert not (out / "model.blend").exists() and not (out / "pages.png").exists()


def test_a_broken_link_among_the_photos_is_a_photo_that_cannot_be_read(tmp_path):
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    (tmp_path / "gone.jpg").symlink_to(tmp_path / "nowhere.jpg")
    stats = source_stats([photo, tmp_path / "gone.jpg"])
    assert stats[str((tmp_path / "gone.jpg").resolve())] == [None, None]


def test_a_record_keeps_paths_in_the_folder_relative_and_reads_them_in_a_copy(tmp_path):
    import shutil
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    out = tmp_path / "out"
    out.mkdir()
    resume = Resume(out, [("surface", {}, ())], source_stats([photo]))
    resume.start("surface")
    (out / "mesh.obj").write_text("v 0 0 0")
    resume.finish("surface", {"textured_mesh": str(out / "mesh.obj"), "photos": str(photo)})
    assert str(out) not in (out / RECORDS / "surface.json").read_text()
    shutil.copytree(out, tmp_path / "copy", copy_function=shutil.copy2)
    copy = Resume(tmp_path / "copy", [("surface", {}, ())], source_stats([photo]))
    assert copy.skip("surface")
    assert copy.figures("surface") == {"textured_mesh": str(tmp_path / "copy" / "mesh.obj"), "photos": str(photo)}


def fake_resume(out, photo, options=None):
    options = options or {}
    return Resume(out, [(name, options.get(name, {"k": 1}), ()) for name in ("enhance", "reconstruct", "surface")],
                  source_stats([photo]))


def test_states_done_stale_not_run_and_failed(tmp_path):
    photo = tmp_path / "photo.jpg"
    photo.write_text("pixels")
    out = tmp_path / "out"
    out.mkdir()
    assert fake_resume(out, photo).states() == {"enhance": "not run", "reconstruct": "not run", "surface": "not run"}
    run_fake(out, photo)
    assert fake_resume(out, photo).states() == {"enhance": "done", "reconstruct": "done", "surface": "done"}
    # An option of the middle stage: it and the one after it would run again.
    assert fake_resume(out, photo, {"reconstruct": {"k": 2}}).states() == {
        "enhance": "done", "reconstruct": "stale", "surface": "stale"}
    bump(out / "surface.txt")
    assert fake_resume(out, photo).states()["surface"] == "stale"
    # Started and not finished: killed (no error) or raised (its error), until a run finishes it.
    resume = fake_resume(out, photo)
    resume.start("reconstruct")
    states = fake_resume(out, photo).states()
    assert states == {"enhance": "done", "reconstruct": "failed", "surface": "not run"}
    assert "stopped before it finished" in fake_resume(out, photo).failure("reconstruct")
    resume.fail("reconstruct", "no model")
    assert fake_resume(out, photo).failure("reconstruct") == "no model"
    assert run_fake(out, photo) == ["reconstruct", "surface"]
    assert fake_resume(out, photo).states() == {"enhance": "done", "reconstruct": "done", "surface": "done"}
    assert fake_resume(out, photo).failure("reconstruct") is None


def test_a_stage_that_raises_is_failed_with_its_error(tmp_path):
    """The real pipeline on a photo that is not one: enhance raises, its marker keeps why."""
    from uw_addon.pipeline.stages import PipelineOptions
    from uw_addon.pipeline.run import stage_states
    images = tmp_path / "images"
    images.mkdir()
    (images / "a.jpg").write_text("not a photo")
    out = tmp_path / "out"
    out.mkdir()  # an earlier run's (a run into a folder of its own making leaves none of it behind)
    result = run_cli("pipeline", images, "--out", out, "--no-dense", "--no-blender", timeout=120)
    assert result.returncode == 1 and "no photo could be enhanced" in result.stderr
    states, failures = stage_states(out, PipelineOptions(dense=False, blender=False), images)
    assert states == {"enhance": "failed", "reconstruct": "not run", "surface": "not run"}
    assert "a.jpg: not a JPEG" in failures["enhance"]


def test_a_cancelled_stage_is_failed_cancelled(pool_small, tmp_path):
    """The panel's cancel (SIGTERM to the CLI) inside the reconstruct stage."""
    from tests.helpers import interrupt_cli
    from uw_addon.pipeline.stages import PipelineOptions
    from uw_addon.pipeline.run import stage_states
    out = tmp_path / "out"
    run = interrupt_cli("pipeline", pool_small, "--out", out, "--no-dense", "--no-blender",
                        when="SIFT features: photo 3/", signals=("SIGTERM",), to_group=False, deadline=10)
    assert run.returncode == 130, run.stderr[-2000:]
    states, failures = stage_states(out, PipelineOptions(dense=False, blender=False), pool_small)
    assert states == {"enhance": "done", "reconstruct": "failed", "surface": "not run"}
    assert failures == {"reconstruct": "cancelled"}


@pytest.mark.parametrize("argv, message", [
    (("--no-dense", "--until", "dense"), "--until dense: not a stage of this run"),
    (("--from", "surface", "--until", "reconstruct"), "--until reconstruct comes before --from surface"),
])
def test_until_names_a_later_stage_of_the_run(tmp_path, argv, message):
    result = run_cli("pipeline", ROOT / "samples" / "pool" / "images", "--out", tmp_path / "out", *argv, timeout=120)
    assert result.returncode == 1 and message in result.stderr, result.stderr
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ the real pipeline

pipeline_args = ("--page-size", "256", "--pages", "1", "--mesh-depth", "6", "--dense-quality", "low",
                 "--sparse-quality", "colmap", "--web", "--web-faces", "2000", "--web-page-size", "128", "--json")


def test_web_without_the_blender_stage_is_refused_before_anything(tmp_path):
    out = tmp_path / "out"
    result = run_cli("pipeline", ROOT / "samples" / "pool" / "images", "--out", out, "--no-blender", "--web",
                     timeout=120)
    assert result.returncode == 1 and "--web needs the blender stage" in result.stderr
    assert not out.exists()


def test_the_photo_folder_as_the_output_folder_is_refused(tmp_path):
    import shutil
    photos = tmp_path / "photos"
    shutil.copytree(ROOT / "samples" / "pool" / "images", photos)
    result = run_cli("pipeline", photos, "--out", photos, timeout=120)
    assert result.returncode == 1 and "the photo folder itself" in result.stderr
    assert sorted(p.name for p in photos.iterdir()) == sorted(p.name for p in (ROOT / "samples" / "pool" /
                                                                                "images").iterdir())


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    import cv2
    folder = tmp_path_factory.mktemp("resume") / "images"
    folder.mkdir()
    for path in sorted((ROOT / "samples" / "pool" / "images").glob("*.jpg"))[:6]:
        photo = cv2.imread(str(path))
        cv2.imwrite(str(folder / path.name), cv2.resize(photo, (400, 225), interpolation=cv2.INTER_AREA))
    return folder


@pytest.fixture(scope="module")
def finished(photos):
    """An uninterrupted run: its output folder, summary and files."""
    out = photos.parent / "out"
    result = run_cli("pipeline", photos, "--out", out, *pipeline_args, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = last_json(result.stdout)
    assert summary["steps"]["web"]["faces"] <= 2000 * 1.05 and (out / "model_web.glb").is_file()
    return out, comparable(summary), set(snapshot(out))


# What depends on the texture atlas: xatlas packs the same mesh into 2 or 3 pages from one run
# to the next (measured here: three runs of the surface stage on the same mesh gave 3, 2, 3), so
# the page count and everything measured on the pages is not a figure two runs share.
TEXTURE_DEPENDENT = {"texture_pages", "faces_without_photo", "faces_filled_from_neighbours", "recolour", "bytes", "pages", "faces"}
# How the dense stage got its maps (computed, or kept from its stopped run), not what they are.
HOW = {"seconds", "skipped", "reused"}


def comparable(summary):
    """A summary's figures, without the times and what depends on the texture atlas."""
    def strip(value):
        if isinstance(value, dict):
            return {k: strip(v) for k, v in value.items() if k not in HOW | TEXTURE_DEPENDENT}
        if isinstance(value, list):
            return [strip(v) for v in value]
        return value
    return strip(json.loads(json.dumps(summary, default=str)))


pytestmark_slow = pytest.mark.slow  # the real pipeline, about a minute each


@pytestmark_slow
def test_a_rerun_with_nothing_changed_runs_no_stage(finished, photos):
    out, summary, files = finished
    before = snapshot(out)
    started = time.monotonic()
    result = run_cli("pipeline", photos, "--out", out, *pipeline_args, timeout=300)
    seconds = time.monotonic() - started
    assert result.returncode == 0, result.stderr[-3000:]
    rerun = last_json(result.stdout)
    assert rerun["skipped"] == list(STAGE_NAMES)
    assert "enhance: skipped, up to date" in result.stderr
    assert comparable(rerun) == summary and snapshot(out) == before  # not a file rewritten
    # The report, rewritten, still has every stage's section: its figures from its record.
    report = (out / "report.html").read_text()
    for name in rerun["skipped"]:
        section = report[report.index(f'id="stage-{name}"'):].split("</section>")[0]
        assert "up to date, skipped" in section and "<table>" in section, name
    assert "report/top_view.png" in report and (out / "report" / "top_view.png").is_file()
    # The import of the CLI and a stat of each file: a fraction of what the stages took when they ran.
    ran = sum(figures["seconds"] for figures in rerun["steps"].values())
    assert seconds < ran / 3, (seconds, ran)


# Progress fractions inside each stage (pipeline._STEPS: enhance 0-0.05, reconstruct -0.40,
# dense -0.70, surface -0.88, blender -0.97, web -1.0).
INSIDE = {"dense": (0.45, 0.69), "surface": (0.72, 0.87), "blender": (0.9, 0.96)}


@pytestmark_slow
@pytest.mark.parametrize("stage", ["dense", "surface", "blender"])
def test_killed_in_a_stage_then_rerun_gives_what_an_uninterrupted_run_gave(finished, photos, stage):
    out, summary, files = finished
    recorded = comparable(json.loads((out / "summary.json").read_text()))  # earlier tests re-ran stages
    low, high = INSIDE[stage]
    child = subprocess.Popen([sys.executable, "-m", "uw_addon", "pipeline", str(photos), "--out", str(out),
                              *pipeline_args, "--progress-lines", "--from", stage],
                             stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, env=python_env(), cwd=ROOT)
    killed_at, skipped_by_killed_run = None, []
    for line in child.stderr:
        if ": skipped, up to date" in line:
            skipped_by_killed_run.append(line.split(": skipped, up to date")[0].split()[-1])
        if line.startswith("PROGRESS ") and low <= float(line.split()[1]) <= high:
            child.send_signal(signal.SIGKILL)
            killed_at = line.strip()
            break
    child.wait(timeout=600)
    assert killed_at, f"no progress line of {stage} seen"
    assert not (out / RECORDS / f"{stage}.json").exists()
    # The report, as a watcher saw it when the run died: the stage killed is the one running.
    report = (out / "report.html").read_text()
    assert 'class="state running"' in report[report.index(f'id="stage-{stage}"'):].split("</section>")[0]
    result = run_cli("pipeline", photos, "--out", out, *pipeline_args, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    rerun = last_json(result.stdout)
    order = list(STAGE_NAMES)
    assert rerun["skipped"] == order[:order.index(stage)], killed_at
    # The stages neither run ran: their figures as recorded, exactly. The others ran again: their
    # figures as an uninterrupted run's, to within run-to-run variation. Besides the stage killed
    # and those after, the killed run itself may have re-run one before: `--from blender` runs
    # the surface again, whose pages the last blender stage recoloured in place.
    assert "enhance" in skipped_by_killed_run and set(skipped_by_killed_run) <= set(rerun["skipped"]), \
        skipped_by_killed_run
    figures = comparable(rerun)
    for name in order:
        reference = recorded if name in skipped_by_killed_run else summary
        same = figures["steps"][name] == recorded["steps"][name] if name in skipped_by_killed_run else \
            close(figures["steps"][name], summary["steps"][name])
        assert same, (killed_at, name, "recorded" if reference is recorded else "uninterrupted",
                      differences(figures["steps"][name], reference["steps"][name]))
    pages = rerun["steps"]["surface"]["texture_pages"]
    assert set(snapshot(out)) - page_files(files) == files - page_files(files), killed_at
    names = [Path(path).name for path in page_files(set(snapshot(out)))]
    assert sum(bool(re.fullmatch(r"textured\.1\d{3}\.png", name)) for name in names) == pages, killed_at  # none stale


def differences(a, b, path=""):
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in differences(a.get(k), b.get(k), f"{path}/{k}")]
    return [] if a == b else [f"{path}: {a!r:.200} != {b!r:.200}"]


def close(a, b, relative=0.03):
    """The same figures, numbers within ``relative`` of each other. Two runs of a stage on
    the same input differ a little here, resumed or not (COLMAP's fusion and Poisson run on
    several threads): the same six depth maps fused twice meshed into 6845 and 6841 faces; the
    same Poisson mesh trimmed twice lost 1726 and 1727; over fresh clones the surface stage
    after a re-run removed 1971 vs 1978 and 1993 vs 1964 faces (1.5%), so 1% failed at times."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(close(a[k], b[k], relative) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(close(x, y, relative) for x, y in zip(a, b))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool):
        return abs(a - b) <= relative * max(abs(a), abs(b), 1e-9)
    return a == b


def page_files(files):
    """The texture pages (and their recolour backups), as many as the atlas had pages."""
    return {path for path in files if re.search(r"textured\.1\d{3}\.png$", path)}


def _tree_digest(folder):
    import hashlib
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(folder)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def _blend_links(blend):
    """Every file path the .blend names (images and libraries), absolute."""
    code = ("import bpy, json, sys\n"
            f"bpy.ops.wm.open_mainfile(filepath={str(blend)!r})\n"
            "paths = [bpy.path.abspath(i.filepath) for i in bpy.data.images if i.filepath]\n"
            "paths += [bpy.path.abspath(l.filepath) for l in bpy.data.libraries]\n"
            "print('LINKS ' + json.dumps(paths))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    line = next(line for line in result.stdout.splitlines() if line.startswith("LINKS "))
    return [str(Path(p).resolve()) for p in json.loads(line[6:])]


@pytestmark_slow
def test_a_copied_or_moved_folder_resumes_on_its_own_files(finished, photos, tmp_path):
    """cp -a of a finished folder, then a run in the copy that re-runs the blender stage: the
    original is untouched and the copy's model.blend links only the copy's files; the same after
    the original is moved away."""
    import shutil
    out = finished[0]
    original = tmp_path / "original"
    shutil.copytree(out, original, symlinks=True, copy_function=shutil.copy2)  # a folder of its own to move
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-a", str(original), str(copy)], check=True)
    before = _tree_digest(original)
    for shading, moved in (("unlit", False), ("principled", True)):
        if moved:
            original.rename(tmp_path / "moved-away")
        result = run_cli("pipeline", photos, "--out", copy, *pipeline_args, "--shading", shading, timeout=900)
        assert result.returncode == 0, result.stderr[-3000:]
        rerun = last_json(result.stdout)
        assert "blender" not in rerun["skipped"] and "reconstruct" in rerun["skipped"], rerun["skipped"]
        links = _blend_links(copy / "model.blend")
        assert links and all(link.startswith(str(copy.resolve()) + os.sep) for link in links), links
        assert _tree_digest(tmp_path / ("moved-away" if moved else "original")) == before


@pytestmark_slow
def test_two_surface_stages_on_the_same_inputs_write_the_same_bytes(finished, tmp_path):
    """Poisson on one thread (its default): the mesh, the OBJ and the pages are bit-identical."""
    import hashlib
    import shutil
    digests = []
    for run in ("a", "b"):
        workspace = tmp_path / run
        shutil.copytree(finished[0] / "workspace", workspace, symlinks=True)
        shutil.rmtree(workspace / "textured")
        (workspace / "meshed-poisson.ply").unlink()
        result = run_cli("surface", workspace, "--page-size", "256", "--pages", "1", "--mesh-depth", "6",
                         "--json", timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        files = [workspace / "meshed-poisson.ply", *sorted((workspace / "textured").glob("textured.*"))]
        digests.append({path.name: hashlib.sha256(path.read_bytes()).hexdigest() for path in files})
    assert digests[0] == digests[1] and len(digests[0]) >= 4, digests
