"""``report.html``: the pipeline's run as a page, readable offline.

Per stage a section with its state, its time, its figures and its pictures; the pictures
are files beside the page (``report/``), linked by relative paths; the page has no script
and loads nothing from the network. Plain Python: the summary's figures and the pictures'
paths in, the page out; every text from the run is escaped.
"""

from __future__ import annotations

import html
import urllib.parse
import json
import os
from pathlib import Path

from ..io.files import atomic_write_text
from .stages import TITLES

REPORT = "report.html"
PICTURES = "report"  # the pictures' folder, beside the page

# What each stage's pictures are, by file name in PICTURES (a glob): caption.
STAGE_PICTURES = {
    "enhance": [("enhance_*.png", "before (left) and after (right) enhancement, with the L histograms")],
    "reconstruct": [("top_view.png", "the sparse model from above: points in their colours, cameras and "
                                     "where they look")],
    "blender": [("render_untrimmed.png", "before trimming: the Poisson mesh with its vertex colours"),
                ("render_trimmed.png", "after trimming: the textured mesh before recolouring"),
                ("render_recoloured.png", "after recolouring: the final model"),
                ("colour_cast.png", "the colour cast before and after recolouring: pages and a/b histograms")],
}

_STYLE = """
body { font: 15px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1100px; padding: 0 16px 40px;
       color: #1c2430; background: #f6f7f9; }
h1 { margin: 24px 0 4px; } .meta { color: #556; margin: 0 0 16px; }
nav a { margin-right: 12px; }
section { background: #fff; border: 1px solid #dde1e7; border-radius: 8px; margin: 16px 0; padding: 4px 18px 14px; }
h2 { margin: 12px 0 6px; font-size: 1.25em; }
.state { font-weight: 600; } .state.done { color: #1d7a35; } .state.skipped { color: #356b9a; }
.state.running, .state.waiting { color: #8a6d00; } .state.failed { color: #b3261e; }
table { border-collapse: collapse; margin: 8px 0; }
td { border-top: 1px solid #eceff3; padding: 3px 12px 3px 0; vertical-align: top; }
td.key { color: #556; white-space: nowrap; } td.value { font-family: ui-monospace, monospace; word-break: break-all; }
.pictures { display: flex; flex-wrap: wrap; gap: 14px; margin: 10px 0; }
figure { margin: 0; flex: 0 1 calc(50% - 7px); min-width: 320px; }
figure img { width: 100%; height: auto; border: 1px solid #ccd; display: block; }
figcaption { color: #445; font-size: 0.92em; margin-top: 3px; } .note { color: #8a6d00; }
"""


def _format(value) -> str:
    if value is None or (isinstance(value, (list, tuple, dict)) and not value):
        return "none"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) for v in value) and len(value) <= 8:
        return ", ".join(_format(v) for v in value)
    if isinstance(value, (list, dict)):
        text = json.dumps(value, default=str)
        return text if len(text) <= 400 else text[:400] + " ..."
    return str(value)


def _rows(figures: dict, prefix: str = "") -> list:
    """(key, text) rows: nested dicts flattened as ``outer / inner``."""
    rows = []
    for key, value in figures.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            rows += _rows(value, f"{name} / ")
        else:
            rows.append((name, _format(value)))
    return rows


def _figure(src: str, caption: str) -> str:
    src = html.escape(urllib.parse.quote(src))  # a link to the picture at its own size; '#', '?', '%' in names
    return (f'<figure><a href="{src}"><img src="{src}" alt="{html.escape(caption)}"></a>'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def build_html(summary: dict, stages: list, pictures: dict, notes: dict | None = None, running: str | None = None,
               failed: str | None = None) -> str:
    """The page. ``summary``: the pipeline's (``steps``: each stage's figures, ``skipped``...);
    ``stages``: the run's stage names in order (each gets a section, run or not yet);
    ``pictures``: {stage: [(path relative to the page, caption)]}; ``notes``: {stage: [text]},
    e.g. why a picture is missing; ``running``, ``failed``: the stage running or failed, if any."""
    notes = notes or {}
    steps = summary.get("steps", {})
    skipped = set(summary.get("skipped", ()))
    finished = "seconds" in summary
    title = "Underwater photogrammetry run"
    head = (f"<p class=\"meta\">photos: {html.escape(str(summary.get('images', '')))}<br>"
            f"output: {html.escape(str(summary.get('out', '')))}<br>"
            + (f"finished in {_format(summary['seconds'])} s" if finished else
               f"failed in {html.escape(str(failed))}" if failed else "running: this page is rewritten as each "
               "stage finishes; reload to follow") + "</p>")
    nav = "<nav>" + "".join(f'<a href="#stage-{html.escape(name)}">{html.escape(TITLES.get(name, name))}</a>'
                            for name in stages) + "</nav>"
    sections = []
    for name in stages:
        figures = steps.get(name)
        if name == failed:
            state, text = "failed", "failed"
        elif name in skipped:
            state, text = "skipped", "up to date, skipped"
        elif figures is not None:
            state, text = "done", "done"
        elif name == running:
            state, text = "running", "running"
        else:
            state, text = "waiting", "not run yet"
        seconds = (figures or {}).get("seconds")
        time_text = "" if not isinstance(seconds, (int, float)) else (
            f"; it took {_format(seconds)} s when it ran" if state == "skipped" else f" in {_format(seconds)} s")
        if state == "skipped":
            time_text = f" (figures from its record of the run that made them{time_text})"
        parts = [f'<section id="stage-{html.escape(name)}"><h2>{html.escape(TITLES.get(name, name))}</h2>',
                 f'<p><span class="state {state}">{html.escape(text)}</span>{html.escape(time_text)}</p>']
        if figures:
            parts.append("<table>" + "".join(
                f'<tr><td class="key">{html.escape(key)}</td><td class="value">{html.escape(value)}</td></tr>'
                for key, value in _rows(figures)) + "</table>")
        parts += [f'<p class="note">{html.escape(note)}</p>' for note in notes.get(name, ())]
        if pictures.get(name):
            parts.append('<div class="pictures">' + "".join(_figure(src, caption) for src, caption in pictures[name])
                         + "</div>")
        parts.append("</section>")
        sections.append("".join(parts))
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width\"><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head><body><h1>{html.escape(title)}</h1>{head}{nav}"
            + "\n".join(sections) + "</body></html>\n")


def stage_pictures(out_dir: Path, stages: list) -> tuple:
    """({stage: [(relative path, caption)]} of the pictures found in ``out_dir/report``,
    {stage: [note]} naming each stage's expected pictures that are not there)."""
    out_dir = Path(out_dir)
    found, missing = {}, {}
    for name in stages:
        for pattern, caption in STAGE_PICTURES.get(name, ()):
            paths = sorted((out_dir / PICTURES).glob(pattern))
            if not paths:
                missing.setdefault(name, []).append(f"no picture: {caption}")
            for path in paths:
                label = caption if len(paths) == 1 else f"{path.stem.split('_', 1)[-1]}: {caption}"
                found.setdefault(name, []).append((Path(os.path.relpath(path, out_dir)).as_posix(), label))
    return found, missing


def write_report(out_dir, summary: dict, stages: list, notes: dict | None = None, running: str | None = None,
                 failed: str | None = None) -> Path:
    """``out_dir/report.html`` for the run so far, written atomically (a reader never sees half a
    page); a stage that has finished and lacks one of its pictures says so."""
    out_dir = Path(out_dir)
    finished = summary.get("steps", {})
    # Only a stage with figures in this run shows pictures: the others' are the last run's.
    pictures, missing = stage_pictures(out_dir, [name for name in stages if name in finished])
    merged = {name: list((notes or {}).get(name, ())) + (missing.get(name, []) if name in finished else [])
              for name in stages}
    path = out_dir / REPORT
    atomic_write_text(path, build_html(summary, stages, pictures, merged, running, failed))
    return path


def remove_stage_pictures(out_dir, stage: str) -> None:
    """Before ``stage`` runs again: its pictures of the last run go, and any picture's temporary
    file a killed run left (``atomic_path``'s ``.NAME.*.part.EXT``)."""
    for pattern in [pattern for pattern, _ in STAGE_PICTURES.get(stage, ())] + [".*.part.*"]:
        for path in (Path(out_dir) / PICTURES).glob(pattern):
            path.unlink(missing_ok=True)
