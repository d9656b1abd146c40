"""Resume: each pipeline stage records what it was run on and what it wrote, so a re-run
skips a stage whose record still matches and whose outputs are intact.

``OUT/stage_records/STAGE.json`` holds the project's version, the stage's options, the
digest of the record before it (``after``: its inputs are the earlier stages' outputs, so
a stage that re-ran makes every later record stale), for the first stage the sizes and
mtimes of the source photos, the stage's outputs (size and mtime in ns of every file in
the output folder that was new or changed while it ran) and its figures for the summary.
A record is written atomically after the stage's outputs: a stage killed before it has no
record and runs again. While a stage runs, ``STAGE.started.json`` says so (with the error
when it raised or was cancelled); a stage that finished has its record and no marker, so a
marker without a record is a stage that started and did not finish (:func:`.run.stage_states`).

A later stage may change an earlier stage's files in place (the recolouring rewrites the
texture pages); the earlier file then counts as intact when the later record holds it as
it is now, and the earlier stage runs again whenever that later stage does (the later
stage must start from the earlier stage's own files, not from its own rewrite of them).
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import re
import time
from pathlib import Path

from .. import __version__
from ..io.files import atomic_write_text, stat_pair
from .stages import OWNS, STAGE_NAMES

RECORDS = "stage_records"
# What uw_addon.io.files.atomic_path names its temporary files (mkstemp: 8 random characters):
# a killed write leaves one behind, which the stage's next run would not replace.
_ATOMIC_TEMPORARY = re.compile(r"^\..*\.[A-Za-z0-9_]{8}\.part(\.[^.]*)?$")
# The pipeline's own bookkeeping, rewritten every run: the summary, the records, the report and its pictures.
_NOT_OUTPUTS = {RECORDS, "summary.json", "report.html", "report"}

# How a record names a path inside the output folder, so that a copied or moved folder resumes on
# its own files; a record of another format (absolute paths) is stale.
OUT = "{OUT}"
FORMAT = 2

# What stage_states says of a stage.
NOT_RUN, DONE, STALE, FAILED = "not run", "done", "stale", "failed"


def _plain(value):
    """``value`` as it reads back from JSON (tuples become lists, paths strings...)."""
    return json.loads(json.dumps(value, default=str, sort_keys=True))


def _portable(value, out_dir: str):
    """``value`` with every path inside ``out_dir`` written relative to it (``{OUT}/...``)."""
    if isinstance(value, dict):
        return {key: _portable(item, out_dir) for key, item in value.items()}
    if isinstance(value, list):
        return [_portable(item, out_dir) for item in value]
    if isinstance(value, str) and (value == out_dir or value.startswith(out_dir + os.sep)):
        return OUT + value[len(out_dir):]
    return value


def _located(value, out_dir: str):
    """The inverse of :func:`_portable` for the output folder the record is read in."""
    if isinstance(value, dict):
        return {key: _located(item, out_dir) for key, item in value.items()}
    if isinstance(value, list):
        return [_located(item, out_dir) for item in value]
    if isinstance(value, str) and (value == OUT or value.startswith(OUT + os.sep)):
        return out_dir + value[len(OUT):]
    return value


def snapshot(out_dir: Path) -> dict:
    """{path relative to out_dir: [size, mtime_ns]} of every file in the output folder."""
    files = {}
    for root, folders, names in os.walk(out_dir):
        relative_root = Path(root).relative_to(out_dir)
        if relative_root == Path("."):
            folders[:] = [f for f in folders if f not in _NOT_OUTPUTS]
            names = [n for n in names if n not in _NOT_OUTPUTS]
        for name in names:
            try:
                files[str(relative_root / name)] = stat_pair(Path(root) / name)
            except FileNotFoundError:  # gone while walking
                continue
    return files


def source_stats(paths) -> dict:
    """{photo: [size, mtime_ns]}; a photo that cannot be read (a broken link) is [None, None]:
    the enhance stage skips it by name, and the first stage runs again once it can be read."""
    stats = {}
    for path in paths:
        try:
            stats[str(Path(path).resolve())] = stat_pair(path)
        except OSError:
            stats[str(Path(path).resolve())] = [None, None]
    return stats


def _digest(record: dict | None) -> str | None:
    if record is None:
        return None
    return hashlib.sha1(json.dumps({key: record[key] for key in ("options", "outputs", "after", "sources")},
                                   sort_keys=True).encode()).hexdigest()


class Resume:
    """The records of one output folder, for the stages of one run, in order."""

    def __init__(self, out_dir: Path, stages: list, sources: dict, from_stage: str | None = None):
        """``stages``: [(name, options, rewrites)] in run order, ``rewrites`` the patterns (relative to
        the output folder) of earlier stages' files the stage writes afresh without reading them,
        which an earlier stage's record does not check; ``sources``: :func:`source_stats` of the photos."""
        self.out_dir = Path(out_dir)
        self.folder = self.out_dir / RECORDS
        self.names = [name for name, _, _ in stages]
        self.options = {name: _plain(options) for name, options, _ in stages}
        self.rewrites = [tuple(rewrites) for _, _, rewrites in stages]
        self.sources = sources
        self.records = {name: self._load(name) for name in self.names}
        self.why = None  # why the first stage to run runs (None: none runs, or --from)
        self.first = self._first_to_run(from_stage)
        self._before = None

    def _load(self, name):
        try:
            return json.loads((self.folder / f"{name}.json").read_text())
        except (OSError, ValueError):
            return None

    def _first_to_run(self, from_stage) -> int:
        """Index of the first stage to run (len(stages): none)."""
        n = len(self.names)
        first = n
        if from_stage is not None:
            order = STAGE_NAMES.index(from_stage)
            first = next((i for i, name in enumerate(self.names) if STAGE_NAMES.index(name) >= order), n)
        relies = {}  # stage index -> later stage indices whose records vouch for its changed files
        previous = None
        for i, name in enumerate(self.names):
            record = self.records[name]
            ok, relies[i] = self._matches(i, record, previous)
            if not ok:
                if i < first:
                    first, self.why = i, ("it has not run" if record is None else
                                          "its record no longer matches its options, inputs or outputs")
                break
            previous = record
        changed = True
        while changed:  # a stage runs again when a later stage it relies on does
            changed = False
            for i in range(first):
                later = [self.names[j] for j in relies.get(i, ()) if j >= first]
                if later:
                    first, changed = i, True
                    self.why = (f"the {later[0]} stage, which runs again, rewrote its files in place; it must "
                                "start from this stage's own")
                    break
        return first

    def _matches(self, i, record, previous):
        name = self.names[i]
        if (record is None or record.get("format") != FORMAT or record.get("version") != __version__
                or record.get("options") != self.options[name]
                or record.get("after") != _digest(previous)
                or record.get("sources") != (self.sources if i == 0 else None)):
            return False, set()
        relies = set()
        rewritten_later = [pattern for later in self.rewrites[i + 1:] for pattern in later]
        for path, stat in record["outputs"].items():
            if any(fnmatch.fnmatch(path, pattern) for pattern in rewritten_later):
                continue
            try:
                now = stat_pair(self.out_dir / path)
            except OSError:
                return False, set()
            if now == stat:
                continue
            later = [j for j in range(i + 1, len(self.names))
                     if (self.records[self.names[j]] or {}).get("outputs", {}).get(path) == now]
            if not later:
                return False, set()
            relies.update(later)
        return True, relies

    def states(self) -> dict:
        """{stage: NOT_RUN | DONE | STALE | FAILED}: DONE for a stage a run would skip, STALE
        for one with a record that a run would run again (its record no longer matches, or an
        earlier stage runs again), FAILED for one that started and did not finish."""
        states = {}
        for i, name in enumerate(self.names):
            if self.records[name] is not None:
                states[name] = DONE if i < self.first else STALE
            else:
                states[name] = FAILED if self.failure(name) is not None else NOT_RUN
        return states

    def failure(self, name) -> str | None:
        """Why ``name`` did not finish (None: it did, or never started)."""
        try:
            marker = json.loads(self._marker(name).read_text())
        except (OSError, ValueError):
            return None
        return marker.get("error") or "stopped before it finished (killed, or still running)"

    def _marker(self, name) -> Path:
        return self.folder / f"{name}.started.json"

    def skip(self, name) -> bool:
        return self.names.index(name) < self.first

    def figures(self, name) -> dict:
        """The stage's figures, its paths in this output folder (wherever the record was written)."""
        return _located(self.records[name]["figures"], str(self.out_dir))

    def start(self, name) -> None:
        """Before running ``name``: the files its last record and every later one name, then
        those records (a kill leaves none that would vouch for files this run rewrites), then
        what the folder holds now."""
        again = STAGE_NAMES[STAGE_NAMES.index(name):]
        # Their files go first (then the records that name them): a stage that now writes
        # fewer files (fewer texture pages) leaves none of the last run's behind.
        for later in again:
            for path in ((self.records.get(later) or self._load(later) or {}).get("outputs") or {}):
                (self.out_dir / path).unlink(missing_ok=True)
            for pattern in OWNS[later]:  # also what a killed run of it wrote before its record
                for path in self.out_dir.glob(pattern):
                    if path.is_file():
                        path.unlink()
        for later in again:
            (self.folder / f"{later}.json").unlink(missing_ok=True)
            self._marker(later).unlink(missing_ok=True)
            self.records[later] = None
        self._write_marker(name, None)
        self._before = snapshot(self.out_dir)  # one walk: a killed write's leftovers go from it
        for path in [p for p in self._before if _ATOMIC_TEMPORARY.match(Path(p).name)]:
            (self.out_dir / path).unlink(missing_ok=True)
            del self._before[path]

    def finish(self, name, figures) -> None:
        """After ``name`` wrote its outputs: its record, written atomically."""
        i = self.names.index(name)
        now = snapshot(self.out_dir)
        outputs = {path: stat for path, stat in now.items() if self._before.get(path) != stat}
        previous = self.records[self.names[i - 1]] if i else None
        record = {"stage": name, "version": __version__, "options": self.options[name],
                  "after": _digest(previous), "sources": self.sources if i == 0 else None,
                  "outputs": outputs, "figures": _portable(_plain(figures), str(self.out_dir)), "format": FORMAT}
        self.folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.folder / f"{name}.json", json.dumps(record, indent=1, sort_keys=True))
        self._marker(name).unlink(missing_ok=True)  # after the record: a kill between leaves both
        self.records[name] = record

    def fail(self, name, error: str) -> None:
        """``name`` raised or was cancelled: its marker keeps why, for :func:`.run.stage_states`."""
        try:
            started = json.loads(self._marker(name).read_text())["started"]
        except (OSError, ValueError, KeyError):
            started = None
        self._write_marker(name, error, started)

    def _write_marker(self, name, error, started=None) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self._marker(name), json.dumps({"stage": name, "started": started or time.time(),
                                                          "error": error}))
