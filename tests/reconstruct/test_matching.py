"""Matching: the pairs each matcher chooses, the survey's own vocabulary tree, and matching in
blocks of pairs, with the real pycolmap on the repository's pool sample (10 underwater frames,
downscaled) and its SIFT features."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import interrupt_cli, last_json, python_env, run_cli
from uw_addon.deps import pycolmap as _pycolmap
from uw_addon.progress import Progress
from uw_addon.reconstruct.matching import (AUTO_EXHAUSTIVE_MAX, MAX_WORDS, MIN_WORDS, VOCAB_TREE_FILE,
                                           ensure_vocab_tree, match_in_blocks, match_photos, resolve_matcher,
                                           tree_words)
from uw_addon.reconstruct.sfm import ReconstructOptions, run_reconstruct

pycolmap = _pycolmap()


@pytest.fixture(scope="module")
def features(pool_small, tmp_path_factory):
    """A database with SIFT features (512 a photo) of the 10 pool frames, no matches."""
    database = tmp_path_factory.mktemp("features") / "database.db"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = 512
    extraction.num_threads = 2
    pycolmap.extract_features(database, pool_small, extraction_options=extraction)
    return database


@pytest.fixture
def database(features, tmp_path):
    copy = tmp_path / "database.db"
    shutil.copy(features, copy)
    return copy


def image_ids(database) -> dict:
    with pycolmap.Database.open(database) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def test_auto_matches_every_pair_of_a_small_survey_and_retrieves_on_a_large_one():
    assert resolve_matcher("auto", 10) == resolve_matcher("auto", AUTO_EXHAUSTIVE_MAX) == "exhaustive"
    assert resolve_matcher("auto", AUTO_EXHAUSTIVE_MAX + 1) == "vocabtree"
    assert resolve_matcher("sequential", 5000) == "sequential"
    assert ReconstructOptions().matcher == "auto"  # what the resume record compares stays "auto"


def test_the_tree_grows_with_the_descriptors_in_powers_of_two_within_its_bounds():
    sizes = [tree_words(n) for n in (0, 100, 10_000, 300_000, 1_000_000, 5_000_000, 80_000_000)]
    assert sizes == sorted(sizes)
    assert all(size & (size - 1) == 0 for size in sizes)
    assert sizes[0] == 1 and sizes[1] == 64  # never more words than descriptors
    assert tree_words(10_000) == MIN_WORDS and tree_words(80_000_000) == MAX_WORDS
    assert tree_words(1_000_000) == 1024


def test_the_tree_is_built_from_the_survey_once_and_then_reused(database, tmp_path):
    tree_path = tmp_path / "workspace" / VOCAB_TREE_FILE
    first = ensure_vocab_tree(database, tree_path, Progress(), num_threads=2)
    assert first["built"] and first["words"] == MIN_WORDS
    assert pycolmap.VisualIndex.read(tree_path).num_visual_words() == MIN_WORDS
    made = tree_path.stat().st_mtime_ns, tree_path.read_bytes()
    again = ensure_vocab_tree(database, tree_path, Progress(), num_threads=2)
    assert not again["built"] and (tree_path.stat().st_mtime_ns, tree_path.read_bytes()) == made
    assert [p.name for p in tree_path.parent.iterdir()] == [VOCAB_TREE_FILE]  # no temporary left


def test_blocks_of_pairs_advance_the_progress_and_skip_pairs_already_matched(database, tmp_path):
    """Matching the same database again only matches what is missing: a pair that holds
    matches and a verified geometry (planted here: three matches) is left as it is."""
    ids = image_ids(database)
    names = sorted(ids)
    pairs = [(a, b) for i, a in enumerate(names[:5]) for b in names[i + 1:5]]  # 10 pairs
    planted = np.array([[0, 0], [1, 1], [2, 2]], np.uint32)
    with pycolmap.Database.open(database) as db:
        db.write_matches(ids[pairs[0][0]], ids[pairs[0][1]], planted)
        geometry = pycolmap.TwoViewGeometry()
        geometry.inlier_matches = planted
        db.write_two_view_geometry(ids[pairs[0][0]], ids[pairs[0][1]], geometry)
    updates = []
    progress = Progress(on_update=lambda fraction, message: updates.append((fraction, message)))
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    blocks = match_in_blocks(database, pairs, matching, tmp_path, progress, block_size=3)
    assert blocks == 4
    assert [m for _, m in updates[:4]] == ["matching pairs 1-3 of 10", "matching pairs 4-6 of 10",
                                          "matching pairs 7-9 of 10", "matching pairs 10-10 of 10"]
    assert [f for f, _ in updates] == sorted(f for f, _ in updates) and updates[-1][0] == 1.0
    with pycolmap.Database.open(database) as db:
        assert db.num_matched_image_pairs() == 10
        assert np.array_equal(db.read_matches(ids[pairs[0][0]], ids[pairs[0][1]]), planted)
        assert db.num_matches() > 10 * 50  # the others were matched for real
    assert not (tmp_path / ".pairs.txt").exists()


def test_blocks_of_pairs_match_as_colmaps_exhaustive_matcher_does(database, tmp_path):
    reference = tmp_path / "reference.db"
    shutil.copy(database, reference)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 2
    pycolmap.match_exhaustive(reference, matching)
    names = sorted(image_ids(database))
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    match_in_blocks(database, pairs, matching, tmp_path, Progress(), block_size=7)

    def verified(path):
        with pycolmap.Database.open(path) as db:
            ids, geometries = db.read_two_view_geometries()
            return {pycolmap.pair_id_to_image_pair(pair): len(g.inlier_matches)
                    for pair, g in zip(ids, geometries)}
    ours, colmaps = verified(database), verified(reference)
    assert ours.keys() == colmaps.keys() and len(ours) == 45
    # RANSAC draws its samples afresh per call: the inliers of a pair agree within a few.
    assert all(abs(ours[p] - colmaps[p]) <= max(3, 0.05 * colmaps[p]) for p in ours), (ours, colmaps)


def test_a_photo_name_with_a_space_is_matched_in_one_go(database):
    """COLMAP's list of pairs cannot hold a name with a space: COLMAP's own matcher then runs
    over the same pairs at once."""
    with pycolmap.Database.open(database) as db:
        image = db.read_all_images()[0]
        image.name = "frame with spaces.jpg"
        db.update_image(image)
    updates = []
    progress = Progress(on_update=lambda fraction, message: updates.append(message))
    matched = match_photos(database, ReconstructOptions(matcher="exhaustive", num_threads=2), 10,
                           database.parent / VOCAB_TREE_FILE, progress)
    assert matched["pairs"] == 45 and matched["blocks"] == 1
    assert any("in one go" in message for message in updates)
    with pycolmap.Database.open(database) as db:
        assert db.num_matched_image_pairs() == 45


NO_NETWORK_RUN = """
import sys
import cv2
from uw_addon.progress import Progress
from uw_addon.reconstruct.matching import match_photos
from uw_addon.reconstruct.sfm import ReconstructOptions
if __name__ == "__main__":
    database, tree = sys.argv[1:3]
    for options in (ReconstructOptions(matcher="vocabtree", vocabtree_images=4, num_threads=2),
                    ReconstructOptions(matcher="sequential", sequential_overlap=1, loop_detection=True,
                                       num_threads=2)):
        print(match_photos(database, options, 10, tree, Progress())["pairs"])
"""


def test_the_tree_is_always_given_so_nothing_is_downloaded(database, tmp_path):
    """Run in a network namespace of its own with no network at all: COLMAP, given no tree,
    would try to download one there and fail ("Failed to download file")."""
    if shutil.which("unshare") is None or subprocess.run(["unshare", "-rn", "true"]).returncode != 0:
        pytest.skip("no unshare -rn (a network namespace) here")
    script = tmp_path / "match.py"
    script.write_text(NO_NETWORK_RUN)
    tree = tmp_path / VOCAB_TREE_FILE
    run = subprocess.run(["unshare", "-rn", sys.executable, str(script), str(database), str(tree)],
                         capture_output=True, text=True, timeout=170, env=python_env())
    assert run.returncode == 0, run.stderr[-3000:]
    assert "ownload" not in run.stderr, run.stderr[-3000:]
    vocabtree_pairs, sequential_pairs = map(int, run.stdout.split())
    assert vocabtree_pairs < 45  # retrieval: not every pair
    assert sequential_pairs > 9  # loop detection added pairs to the 9 neighbours in name order
    assert tree.is_file()


@pytest.mark.slow
def test_vocabtree_registers_as_many_photos_as_exhaustive_matching(pool_small, tmp_path):
    updates = []
    progress = Progress(on_update=lambda fraction, message: updates.append(message))
    common = dict(max_num_features=1024, undistort=False, num_threads=2)
    exhaustive = run_reconstruct(pool_small, tmp_path / "exhaustive", ReconstructOptions(**common), progress)
    assert exhaustive.matcher == "exhaustive" and exhaustive.matched_pairs == 45  # auto, 10 photos
    assert not (tmp_path / "exhaustive" / VOCAB_TREE_FILE).exists()
    assert "matching pairs 1-45 of 45" in updates  # the child's progress reaches the parent
    workspace = tmp_path / "vocabtree"
    options = ReconstructOptions(matcher="vocabtree", vocabtree_images=5, **common)
    retrieved = run_reconstruct(pool_small, workspace, options)
    assert retrieved.matcher == "vocabtree" and retrieved.matched_pairs < 45
    assert retrieved.registered >= exhaustive.registered - 1, (retrieved.registered, exhaustive.registered)
    tree = workspace / VOCAB_TREE_FILE
    made = tree.stat().st_mtime_ns
    again = run_reconstruct(pool_small, workspace, options)  # a re-run reuses the workspace's tree
    assert tree.stat().st_mtime_ns == made and again.registered == retrieved.registered


@pytest.mark.slow
def test_a_killed_run_is_taken_up_with_its_features_and_matched_pairs(pool_small, tmp_path):
    workspace = tmp_path / "ws"
    args = ("reconstruct", pool_small, "--workspace", workspace, "--max-features", "1024", "--no-undistort")
    killed = interrupt_cli(*args, when="incremental mapping", signals=("SIGKILL",))
    assert killed.returncode == -9 and not (workspace / "database.db").exists()
    assert len(list(workspace.glob(".uw-reconstruct.*.part"))) == 1  # what a killed run leaves
    done = run_cli(*args, "--json")
    assert done.returncode == 0, done.stderr[-3000:]
    result = last_json(done.stdout)
    resumed = [w for w in result["warnings"] if w.startswith("resumed a killed run's work")]
    assert resumed and "the features of 10 photos" in resumed[0], result["warnings"]
    assert int(resumed[0].split(" and ")[1].split()[0]) > 0  # matched pairs taken up too
    assert result["registered"] == 10
    assert list(workspace.glob(".uw-reconstruct.*.part")) == []
    assert "SIFT features" not in done.stderr  # nothing extracted twice
