"""Which photo pairs to match, and matching them a block of pairs at a time (pycolmap, CPU).

:func:`match_photos` runs in a child process that a cancel kills at once (COLMAP's matcher
honours a cancel only between blocks of 50 x 50 photos: docs/decisions/sparse-matching-child-
process.md). COLMAP's own pair generators choose the pairs: every pair (exhaustive), neighbours
in name order (sequential, optionally with loop detection), neighbours by GPS (spatial), or the
most similar photos found in a vocabulary tree (vocabtree); ``auto`` picks by photo count. The
pairs are then matched with COLMAP's ``match_image_pairs``, a block at a time, so the progress
bar moves per block; COLMAP skips a pair the database already holds matches and a verified
geometry for, so matching the same database again only matches the pairs still missing.

The vocabulary tree (for vocabtree retrieval and sequential loop detection) is built from a
sample of the survey's own descriptors and kept in the workspace, ``vocab_tree.bin``; it is
always given to COLMAP by path, since COLMAP without one downloads a tree from the web.
"""

from __future__ import annotations

import contextlib
import math
import time
from pathlib import Path

import numpy as np

from ..deps import pycolmap as _pycolmap
from ..io.files import atomic_path
from ..processes import run_in_child
from ..progress import Progress

# Up to this many photos, ``auto`` matches every pair; above, it retrieves pairs with the
# vocabulary tree (why: docs/decisions/matcher-default.md).
AUTO_EXHAUSTIVE_MAX = 200
VOCAB_TREE_FILE = "vocab_tree.bin"
# Pairs per call of COLMAP's matcher: one step of the progress bar, seconds of work on a laptop.
PAIRS_PER_BLOCK = 100
# The tree's size (why: docs/decisions/matcher-default.md): a visual word per this many of the
# survey's descriptors, a power of two between the bounds; k-means trains on this many
# descriptors per word, for this many iterations.
DESCRIPTORS_PER_WORD = 1000
MIN_WORDS, MAX_WORDS = 256, 4096
TRAINING_PER_WORD = 50
TREE_ITERATIONS = 20
EMBEDDING_DIM = 64  # bits of the Hamming embedding per descriptor (COLMAP's own trees use 64)


def resolve_matcher(matcher: str, num_images: int) -> str:
    """The matcher that runs: ``auto`` is exhaustive up to AUTO_EXHAUSTIVE_MAX photos,
    vocabtree above; any other choice is itself."""
    if matcher != "auto":
        return matcher
    return "exhaustive" if num_images <= AUTO_EXHAUSTIVE_MAX else "vocabtree"


def tree_words(num_descriptors: int) -> int:
    """Visual words of the tree built over ``num_descriptors`` descriptors: the power of two
    nearest num_descriptors / DESCRIPTORS_PER_WORD within MIN_WORDS..MAX_WORDS, and never more
    words than descriptors."""
    words = 2 ** round(math.log2(max(num_descriptors / DESCRIPTORS_PER_WORD, 1)))
    words = min(max(words, MIN_WORDS), MAX_WORDS)
    while words > max(num_descriptors, 1) and words > 1:
        words //= 2
    return words


def _sample_descriptors(db, count: int, seed: int = 0):
    """About ``count`` descriptors drawn evenly from every photo of the database (a fixed
    seed, so the same database gives the same tree), as COLMAP's float descriptors."""
    pycolmap = _pycolmap()
    images = db.read_all_images()
    per_image = math.ceil(count / max(len(images), 1))
    rng = np.random.default_rng(seed)
    parts, kind = [], pycolmap.FeatureExtractorType.SIFT
    for image in images:
        descriptors = db.read_descriptors(image.image_id)
        data, kind = descriptors.data, descriptors.type
        if len(data) > per_image:
            data = data[np.sort(rng.choice(len(data), per_image, replace=False))]
        parts.append(data.astype(np.float32))
    return pycolmap.FeatureDescriptorsFloat(kind, np.concatenate(parts))


def ensure_vocab_tree(database, tree_path, progress: Progress, num_threads: int = -1) -> dict:
    """The vocabulary tree at ``tree_path``, built from the database's own descriptors unless
    a tree of the size this database calls for (:func:`tree_words`) is there already; written
    atomically. Returns ``{"words", "built", "seconds"}``."""
    pycolmap = _pycolmap()
    tree_path = Path(tree_path)
    started = time.perf_counter()
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        words = tree_words(db.num_descriptors())
        if tree_path.is_file() and pycolmap.VisualIndex.read(tree_path).num_visual_words() == words:
            return {"words": words, "built": False, "seconds": 0.0}
        progress.update(0.0, f"vocabulary tree: sampling the photos' descriptors for {words} words")
        sample = _sample_descriptors(db, TRAINING_PER_WORD * words)
    progress.update(0.1, f"vocabulary tree: {words} words from {len(sample.data):,} descriptors")
    index = pycolmap.VisualIndex.create(sample.data.shape[1], EMBEDDING_DIM)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = words
    build.num_iterations = TREE_ITERATIONS
    build.num_threads = num_threads
    index.build(build, sample)
    with atomic_path(tree_path) as part:
        index.write(part)
    progress.update(1.0, f"vocabulary tree of {words} words written")
    return {"words": words, "built": True, "seconds": round(time.perf_counter() - started, 3)}


def _pairing(matcher: str, options, tree_path: str):
    """COLMAP's pairing options, pair generator class and one-call matcher for ``matcher``."""
    pycolmap = _pycolmap()
    if matcher == "exhaustive":
        return (pycolmap.ExhaustivePairingOptions(), pycolmap.ExhaustivePairGenerator,
                pycolmap.match_exhaustive)
    if matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pairing.loop_detection = options.loop_detection
        pairing.vocab_tree_path = tree_path
        return pairing, pycolmap.SequentialPairGenerator, pycolmap.match_sequential
    if matcher == "spatial":
        return pycolmap.SpatialPairingOptions(), pycolmap.SpatialPairGenerator, pycolmap.match_spatial
    pairing = pycolmap.VocabTreePairingOptions()
    pairing.vocab_tree_path = tree_path
    pairing.num_images = options.vocabtree_images
    pairing.num_threads = options.num_threads
    return pairing, pycolmap.VocabTreePairGenerator, pycolmap.match_vocabtree


def unique_pairs(pairs) -> list:
    """``pairs`` of image ids without self-pairs and repeats (in either order), in the
    generator's order (which keeps a block's photos together)."""
    seen, kept = set(), []
    for a, b in pairs:
        key = (min(a, b), max(a, b))
        if a != b and key not in seen:
            seen.add(key)
            kept.append((a, b))
    return kept


def needs_tree(matcher: str, options) -> bool:
    return matcher == "vocabtree" or (matcher == "sequential" and options.loop_detection)


def match_photos(database, options, num_images: int, tree_path, progress: Progress) -> dict:
    """Match the database's photos with ``options.matcher`` (``auto`` resolved by
    :func:`resolve_matcher`) in a child process a cancel kills; ``tree_path`` is the
    workspace's vocabulary tree (made when the matcher needs it and none fits). Returns
    ``{"matcher", "pairs", "blocks", "tree"}``."""
    matcher = resolve_matcher(options.matcher, num_images)
    progress.update(0.0, f"{matcher} matching of {num_images} photos")
    return run_in_child(_match_in_child, (str(database), options, matcher, str(tree_path)), progress,
                        child_progress=True)


def _match_in_child(database, options, matcher, tree_path, progress):
    pycolmap = _pycolmap()
    tree = None
    if needs_tree(matcher, options):
        tree = ensure_vocab_tree(database, tree_path, progress.sub(0.0, 0.1), options.num_threads)
    progress.update(0.1, f"{matcher} matching: choosing the pairs")
    pairing, generator, match_at_once = _pairing(matcher, options, tree_path)
    with contextlib.closing(pycolmap.Database.open(database)) as db:
        names = {image.image_id: image.name for image in db.read_all_images()}
        pairs = unique_pairs(generator(pairing, db).all_pairs())
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.guided_matching = options.guided_matching
    matching.max_num_matches = options.max_num_matches
    if any(char.isspace() for name in names.values() for char in name):
        # COLMAP's list of pairs is "name1 name2" a line: a name with a space cannot be in it.
        progress.update(0.15, f"{matcher} matching of {len(pairs)} pairs (in one go: a photo's name "
                              f"has a space)")
        match_at_once(database, matching, pairing)
        blocks = 1
    else:
        named = [(names[a], names[b]) for a, b in pairs]
        blocks = match_in_blocks(database, named, matching, Path(database).parent, progress.sub(0.15, 1.0))
    return {"matcher": matcher, "pairs": len(pairs), "blocks": blocks, "tree": tree}


def match_in_blocks(database, named_pairs, matching, scratch, progress: Progress,
                    block_size: int = PAIRS_PER_BLOCK) -> int:
    """Match ``named_pairs`` ((name, name), ...) with COLMAP's ``match_image_pairs``,
    ``block_size`` pairs per call, the progress advancing per block; each block's list of
    pairs is a file in the folder ``scratch`` while it runs. Returns the number of blocks."""
    pycolmap = _pycolmap()
    total = len(named_pairs)
    pair_list = Path(scratch) / ".pairs.txt"
    imported = pycolmap.ImportedPairingOptions()
    imported.match_list_path = str(pair_list)
    blocks = 0
    try:
        for start in range(0, total, block_size):
            block = named_pairs[start:start + block_size]
            progress.update(start / total, f"matching pairs {start + 1}-{start + len(block)} of {total:,}")
            pair_list.write_text("".join(f"{a} {b}\n" for a, b in block), encoding="utf-8")
            pycolmap.match_image_pairs(database, matching, imported)
            blocks += 1
    finally:
        pair_list.unlink(missing_ok=True)
    progress.update(1.0, f"matched {total:,} pairs")
    return blocks
