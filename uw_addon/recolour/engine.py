"""The recolour stage's run: one global grey world over all texture pages of an object, in place.

Adams et al. (section 3.3) concatenate the pages, remove the grey-world cast of the whole and
split it back. The same numbers come out of two streaming passes with one page in memory at a
time (four 8K pages are 3 GiB as float): the statistics (a and b over the covered texels,
binned by L for an OTSU threshold over all pages), then one shift of a and b, solved so that
the mean after clipping reaches the target, applied to every whole page, so no seams appear.
The pages are backed up and replaced as one run (:mod:`.backup`): a cancel or a kill leaves
every texture as it was or fully written.

See docs/decisions/recolour-clipping-shift.md, recolour-page-cache.md,
recolour-colour-table.md and recolour-atomic-run.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io.files import atomic_path, stat_pair, write_synced
from ..io.images import ImageError
from ..progress import Progress, null_progress
from .backup import (RUN_COMPLETE, back_up, close_run, default_backup_dir, every_texture_replaced, interrupted_run,
                     locked, replaced_textures, settle_interrupted, write_manifest)
from .cast import (ClipSample, LabBins, apply_colour_table, clipped_shift, colour_counts, from_lab, lab_of_words,
                   lightness_bins, otsu_threshold, sample_positions, shifted_colour_table, to_lab)
from .options import (NEUTRAL_DELTA_E, BackupFolderError, PageStats, RecolourError, RecolourOptions,
                      RecolourResult, TexturePage)
from .pages import bands, check_page, coverage_mask, decode_page, encode_page, thumbnail
from .picture import draw_picture

# ---------------------------------------------------------------- the two passes

@dataclass
class _Measured:
    page: TexturePage
    stats: PageStats
    bins: LabBins
    colours: tuple | None   # (words, counts) on the colour-table path
    sample: np.ndarray      # LAB (1, n, 3) of covered texels drawn at random, for the clipping solve
    image: np.ndarray | None = None  # the decoded page, kept for the correction pass (cache_bytes)


def _add_lab(bins: LabBins, lab: np.ndarray, mask) -> None:
    pick = (lambda c: c.ravel()) if mask is None else (lambda c: c[mask])
    bins.add(lightness_bins(pick(lab[..., 0])), pick(lab[..., 1]).astype(np.float64),
             pick(lab[..., 2]).astype(np.float64))


def _measure(page: TexturePage, image: np.ndarray, options: RecolourOptions, use_table: bool,
             sample_size: int, seed: int) -> _Measured:
    h, w = image.shape[:2]
    cover = coverage_mask(page, h, w)
    flat = sample_positions(cover, h, w, sample_size, np.random.default_rng(seed))  # fixed: runs repeat
    sample = to_lab(image[flat // w, flat % w, :3][None], page.is_linear)
    bins, colours = LabBins(), None
    if use_table:
        colours = colour_counts(image, cover)
        lab = lab_of_words(colours[0])
        bins.add(lightness_bins(lab[:, 0]), lab[:, 1].astype(np.float64), lab[:, 2].astype(np.float64),
                 weights=colours[1])
    else:
        for rows in bands(h, options.band_rows):
            _add_lab(bins, to_lab(image[rows, :, :3], page.is_linear), None if cover is None else cover[rows])
    return _Measured(page, PageStats(page.name, w, h, str(image.dtype), image.shape[2]), bins, colours, sample)


def _correct(item: _Measured, image: np.ndarray, shift, table, options: RecolourOptions) -> LabBins:
    """Shift ``image`` in place; returns the statistics of the result over the same texels."""
    after = LabBins()
    if item.colours is not None:
        apply_colour_table(image, table)
        words, counts = item.colours
        lab = lab_of_words(table[words])
        after.add(lightness_bins(lab[:, 0]), lab[:, 1].astype(np.float64), lab[:, 2].astype(np.float64), weights=counts)
        return after
    page = item.page
    cover = coverage_mask(page, *image.shape[:2])
    for rows in bands(image.shape[0], options.band_rows):
        lab = to_lab(image[rows, :, :3], page.is_linear)
        lab[..., 1] += shift[0]
        lab[..., 2] += shift[1]
        out = from_lab(lab, image.dtype, page.is_linear)
        image[rows, :, :3] = out
        _add_lab(after, to_lab(out, page.is_linear), None if cover is None else cover[rows])
    return after


def _write_page(page: TexturePage, image: np.ndarray, encoded, commit: contextlib.ExitStack, written: dict):
    if page.array is not None:
        page.new_array = image
    elif page.data is not None:
        page.new_data = encoded
    else:
        # The temporary file is moved into place when ``commit`` closes, with all the others.
        tmp = commit.enter_context(atomic_path(page.path))
        # On disk before the rename replaces the original (whose backup is fsynced):
        # after a power cut the texture is the old or the new one, never empty.
        write_synced(tmp, encoded)  # atomic_path gave it the texture's mode
        # A rename keeps size and mtime: the texture will have these once it is in place.
        written[str(page.path.resolve())] = stat_pair(tmp)


def recolour(pages: list, options: RecolourOptions | None = None, progress: Progress | None = None) -> RecolourResult:
    """Measure the global cast of ``pages`` (as if concatenated) and shift every page by the same amount.

    File pages are rewritten in place (after a backup), ``data`` pages get
    ``new_data``, array pages ``new_array``. Pages that cannot be read or written
    are skipped and listed in ``result.skipped``; the others go on. That includes a
    file page whose backup cannot be made (its backup folder cannot be created or
    written): it is found when the folders are locked, before any page is measured.

    The global cast is measured over the pages that are recoloured only: a skipped page
    counts in nothing, so the written pages come out neutral together and seamless
    among themselves (a skipped page keeps its own cast, which it would have kept anyway).
    """
    options = options or RecolourOptions()
    progress = progress or null_progress()
    result = RecolourResult()
    usable = []
    for page in pages:
        reason = check_page(page)
        if reason:
            result.skipped.append((page.name, reason))
        else:
            usable.append(page)

    folders = {}  # backup folder -> its file pages
    for page in usable:
        if page.path is not None:
            folders.setdefault(_backup_folder(page, options), []).append(page)
    if options.dry_run:  # no lock, nothing written: an interrupted run is measured as it was before
        sources = _sources_before_interrupted_runs(folders, result)
        with ThreadPoolExecutor(1, thread_name_prefix="uw_recolour_io") as io:
            return _recolour(usable, {}, options, progress, result, io, sources)

    def skip(folder, reason):  # these textures stay as they are; the others go on
        nonlocal usable
        result.skipped.extend((page.name, reason) for page in folders[folder])
        gone = {id(page) for page in folders[folder]}  # dataclass == would compare arrays
        usable = [page for page in usable if id(page) not in gone]
        folders[folder] = []

    with contextlib.ExitStack() as locks, ThreadPoolExecutor(1, thread_name_prefix="uw_recolour_io") as io:
        held = set()

        def lock(folder: Path):  # another folder of an interrupted run
            if folder.resolve() not in held:
                locks.enter_context(locked(folder))
                held.add(folder.resolve())

        # Sorted: two runs over overlapping folders race for the same first lock, so one goes through.
        for folder in sorted(folders):
            try:
                locks.enter_context(locked(folder, create=True))
                held.add(folder.resolve())
            except BackupFolderError as error:
                skip(folder, f"no backup can be made: {error}")
        for folder in sorted(folders):
            if not folders[folder]:
                continue
            try:  # before anything is measured: never a mix of recoloured and not recoloured pages
                line, put_back = settle_interrupted(folder, lock)
            except RecolourError as error:
                skip(folder, f"an interrupted recolour could not be settled: {error}")
                continue
            if line:
                result.warnings.append(line)
                result.undone += put_back
        return _recolour(usable, folders, options, progress, result, io)


def _sources_before_interrupted_runs(folders: dict, result: RecolourResult) -> dict:
    """For a dry run: {id(page): the page read from its file from before an interrupted run} for
    the pages that run replaced, unless it had replaced them all (then it counts as finished)."""
    before, runs = {}, {}
    for folder in folders:
        group = interrupted_run(folder)
        if group and not every_texture_replaced(group):
            runs[next(iter(group.values()))["run"]["id"]] = group
    for group in runs.values():
        replaced = replaced_textures(group)
        before.update(replaced)
        total = sum(len(m["run"]["textures"]) for m in group.values())
        result.warnings.append(f"an interrupted recolour left {len(replaced)} of its {total} textures recoloured "
                               f"({', '.join(map(str, group))}): measured as they were before it, as a real "
                               "run puts them back first")
    return {id(page): dataclasses.replace(page, path=before[str(page.path.resolve())])
            for pages in folders.values() for page in pages if str(page.path.resolve()) in before}


def _backup_folder(page: TexturePage, options: RecolourOptions) -> Path:
    """Where ``page``'s original goes: beside it, so Restore of any subset of objects finds it there."""
    return Path(options.backup_dir) if options.backup_dir else default_backup_dir(page.path)


def _read(page: TexturePage):
    """(image, None) or (None, ImageError): a decode, possibly in the I/O thread."""
    try:
        return decode_page(page), None
    except ImageError as error:
        return None, error


def _recolour(usable: list, folders: dict, options: RecolourOptions, progress: Progress, result: RecolourResult,
              io: ThreadPoolExecutor, sources: dict | None = None) -> RecolourResult:
    """``folders``: backup folder -> its file pages (as :func:`recolour` locked them).
    ``sources``: {id(page): the page to read instead} (a dry run after an interrupted run)."""
    sources = sources or {}

    def read(page):
        return _read(sources.get(id(page), page))

    # Pass 1: statistics, one page at a time; decoded pages are kept while they fit in cache_bytes,
    # and while a page of the same size still fits, the next one is decoded during this one's statistics.
    measured, total, last_image = [], LabBins(), None
    use_table, cached, ahead = False, 0, None
    sample_size = -(-options.solve_texels // max(1, len(usable)))  # per page; weighted by its texels later
    for number, page in enumerate(usable):
        progress.update(0.4 * number / len(usable), f"measuring {page.name}")
        last_image = None  # an uncached page is dropped before the next is decoded
        image, error = ahead.result() if ahead is not None else read(page)
        ahead = None
        if error is not None:
            result.skipped.append((page.name, str(error)))  # the image's name, then its file's path
            continue
        if image.ndim == 2 or image.shape[2] < 3:
            result.skipped.append((page.name, "grey image: no colour to balance"))
            continue
        if number + 1 < len(usable) and cached + 2 * image.nbytes <= options.cache_bytes:
            ahead = io.submit(read, usable[number + 1])
        use_table = _use_table(image, options, use_table)
        item = _measure(page, image, options, use_table and image.dtype == np.uint8 and not page.is_linear,
                        sample_size, seed=number)
        total += item.bins
        measured.append(item)
        if cached + image.nbytes <= options.cache_bytes:
            item.image, cached = image, cached + image.nbytes
        else:
            last_image = image  # still in memory: the correction pass starts with it
        del image
    if last_image is not None:
        measured[-1].image = last_image
        last_image = None
    if not measured:
        raise RecolourError("nothing to recolour: " + ("; ".join(f"{n}: {r}" for n, r in result.skipped)
                                                      or "no texture images"))

    threshold = -1
    if options.use_otsu:
        threshold = otsu_threshold(total.count)
        result.otsu_l = round(threshold / 2.55, 2)
    result.cast_before, count = total.mean(threshold)
    if count == 0:
        raise RecolourError("no covered texels: the objects' UVs do not cover any texel of their textures")
    for item in measured:
        item.stats.mean_ab, item.stats.covered = item.bins.mean(threshold)
    result.pages = [item.stats for item in measured]
    # Strength s leaves (1 - s) of the cast: the target of the mean after, clipping included.
    result.target_cast = tuple(float(v) + 0.0 for v in (1 - options.strength) * np.asarray(result.cast_before))  # no -0
    progress.update(0.4, "solving the shift that survives clipping")
    result.shift, predicted = _solve_shift(measured, threshold, result)
    if options.dry_run:
        result.cast_after = result.cast_before
        result.residual_cast = tuple(predicted)  # what a run would leave (from the sample)
        progress.update(1.0, "measured (dry run)")
        return result
    if np.hypot(*result.shift) < NEUTRAL_DELTA_E:  # not worth a write: files, packed data and backups stay
        a, b = result.cast_before
        reason = ("the textures are already neutral" if np.hypot(a, b) < NEUTRAL_DELTA_E
                  else f"at strength {options.strength:g} the shift is too small")
        result.warnings.append(f"{reason} (cast a={a:+.2f} b={b:+.2f}, shift under {NEUTRAL_DELTA_E} delta E): "
                               f"nothing written")
        result.cast_after = result.cast_before  # the files are as they were
        result.residual_cast = tuple(np.subtract(result.cast_before, result.target_cast))
        for item in measured:
            item.stats.mean_ab_after = item.stats.mean_ab
        progress.update(1.0, "already neutral: nothing written")
        return result

    kept = {id(item.page) for item in measured}  # the pages skipped since the locking get no backup
    groups = {folder: [page for page in pages if id(page) in kept] for folder, pages in folders.items()}
    run = {"id": uuid.uuid4().hex, "folders": [folder.resolve() for folder, pages in groups.items() if pages]}
    manifests = {}
    try:
        for folder, pages in sorted(groups.items()):
            if pages:
                manifests[folder] = back_up(pages, folder, run)
        after_total, swatches = _correct_and_write(measured, manifests, result.shift, threshold, options, progress, io)
    except BaseException:  # a cancel, or a failure among the replaces: put back what was replaced
        for folder in run["folders"]:
            with contextlib.suppress(Exception):  # else the next run does it
                settle_interrupted(folder)
        raise
    for folder, manifest in manifests.items():  # every new texture is in place: the run is complete
        close_run(folder, manifest, RUN_COMPLETE)
    result.backups = [str(folder) for folder in manifests]
    result.written = [item.page.name for item in measured]
    result.cast_after, _ = after_total.mean(threshold)
    result.residual_cast = tuple(np.subtract(result.cast_after, result.target_cast))
    if np.hypot(*result.residual_cast) >= NEUTRAL_DELTA_E:
        a, b = result.residual_cast
        result.warnings.append(f"the shift could not bring the cast to its target: {a:+.2f},{b:+.2f} from it "
                               f"(too many texels clip)")

    if options.picture:
        result.picture = str(draw_picture(options.picture, [m.page for m in measured], swatches,
                                          total, after_total, result))
    progress.update(1.0, "recoloured")
    return result


def _solve_shift(measured: list, threshold: int, result: RecolourResult):
    """(shift, predicted residual): the shift that brings the mean after (clipped) to the target.

    Each page's sample stands for its counted texels (over the OTSU threshold when asked),
    so a small page weighs as much as its texels, not as its share of the sample."""
    samples = []
    for item in measured:
        keep = lightness_bins(item.sample[0, :, 0]) > threshold
        drawn = int(np.count_nonzero(keep))
        if drawn and item.stats.covered:
            samples.append(ClipSample(item.sample[:, keep], item.stats.covered / drawn,
                                      np.dtype(item.stats.dtype), item.page.is_linear))
        item.sample = None  # not needed any more
    shift, residual, _ = clipped_shift(samples, result.cast_before, result.target_cast)
    return tuple(float(v) for v in shift), residual


def _correct_and_write(measured: list, manifests: dict, shift, threshold: int, options: RecolourOptions,
                       progress: Progress, io: ThreadPoolExecutor):
    """Pass 2: correction; pages still in memory first (so they are freed before others are decoded).
    Returns the statistics after, and the before/after swatches for the picture."""
    shift = tuple(np.float32(v) for v in shift)
    table = shifted_colour_table(*shift) if any(m.colours is not None for m in measured) else None
    after_total, swatches, written = LabBins(), {}, {}
    with contextlib.ExitStack() as commit:
        order = sorted(reversed(range(len(measured))), key=lambda k: measured[k].image is None)
        pending = None  # (page, image, encoding): a page being encoded while the next is corrected
        for step, k in enumerate(order):
            item = measured[k]
            progress.update(0.4 + 0.6 * step / len(measured), f"recolouring {item.page.name}")
            image = item.image if item.image is not None else decode_page(item.page)
            item.image = None
            before = thumbnail(image) if options.picture else None
            after = _correct(item, image, shift, table, options)
            item.stats.mean_ab_after, _ = after.mean(threshold)
            after_total += after
            if options.picture:
                swatches[k] = (before, thumbnail(image))
            if pending is not None:  # every earlier page is in its temporary file before "writing"
                _write_page(pending[0], pending[1], pending[2].result(), commit, written)
                pending = None
            progress.update(0.4 + 0.6 * (step + 0.7) / len(measured), f"writing {item.page.name}")
            if step + 1 < len(order) and measured[order[step + 1]].image is not None:
                # The next page is already in memory: encode this one meanwhile (no extra memory).
                pending = (item.page, image, io.submit(encode_page, item.page, image, options))
            else:
                _write_page(item.page, image, encode_page(item.page, image, options), commit, written)
            del image
        if pending is not None:
            _write_page(pending[0], pending[1], pending[2].result(), commit, written)
            pending = None
        progress.update(0.99, "moving the new textures into place")
        for folder, manifest in manifests.items():
            # Before any texture is replaced: a run killed among the replaces leaves a manifest that
            # knows every new texture as ours, so the next run knows which ones to put back, and
            # keeps the backups of the true originals.
            for entry in manifest["entries"]:
                entry["written"] = written.get(entry["texture"], entry.get("written"))
            write_manifest(folder, manifest)
    # Leaving the ExitStack moved every temporary file into place (on an error, the rest are removed).
    return after_total, swatches


def _use_table(image: np.ndarray, options: RecolourOptions, built: bool) -> bool:
    """Once built, the colour table serves every later 8-bit page; worth it for big pages
    (see docs/decisions/recolour-colour-table.md)."""
    texels = image.shape[0] * image.shape[1]
    return np.little_endian and (built or texels >= options.table_min_texels)
