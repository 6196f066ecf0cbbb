"""``cellmap analyze`` on many images: files, folders, globs and the planes of a time-lapse, resumable.

:func:`plan_batch` turns what the user named into :class:`BatchItem` (one image, or one frame of a time-lapse
with ``frame="all"``), each with its own output subfolder; :func:`run_batch` runs the one-image
:func:`cellmap.pipeline.analyze` on every item not done yet (in parallel processes with ``workers > 1``), with a
progress bar over images, then writes into the batch folder

* ``cells.csv``: every cell of every image, with ``image`` and ``frame`` columns first (the table CellProfiler
  and pandas users pool);
* ``summary.csv``: one row per image: its status, cell counts, median ψ and effective stress, time and folder;
* ``batch.json``: the command, the settings and the items.

An item counts as done, and is not redone, when its subfolder holds every output of ``analyze`` and its
``run.json`` records the same settings, the same frame and the same image bytes (SHA-256). A failed image is
reported in ``summary.csv`` and on stderr and does not stop the others; a rerun tries it again.
"""

from __future__ import annotations

import dataclasses
import glob
import json
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cellmap.core.jsonable import to_jsonable

#: Files of a batch folder besides the per-image subfolders.
BATCH_FILES = ("cells.csv", "summary.csv", "batch.json")
IMAGE_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg")
SUMMARY_COLUMNS = ("image", "frame", "status", "n_cells", "n_influenced", "n_isolated", "n_without_psi",
                   "psi_median", "effective_stress_median_pa", "pixel_size_um", "method", "seconds", "folder",
                   "warnings", "error")


class BatchError(ValueError):
    """A batch that cannot run as asked (no images, a folder holding foreign files, ...)."""


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """One analysis of a batch: an image (one frame of it for a time-lapse) and its output subfolder name."""

    image: Path
    frame: int | None
    folder: str


def is_batch(inputs: Sequence[str], frame) -> bool:
    """Whether the command names more than one image (several, a folder, a glob, or every frame)."""
    return len(inputs) != 1 or frame == "all" or Path(inputs[0]).is_dir() or _is_glob(inputs[0])


def expand_images(inputs: Sequence[str]) -> list[Path]:
    """The image files named by ``inputs``: files as given, folders' images (not recursive) and globs, each
    sorted by name, duplicates dropped; nothing found is an error naming the input."""
    found: list[Path] = []
    for text in inputs:
        path = Path(text)
        if path.is_dir():
            images = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                            and not p.name.startswith("."))
            if not images:
                raise BatchError(f"the folder {text} holds no image ({', '.join(IMAGE_SUFFIXES)})")
            found += images
        elif _is_glob(text) and not path.exists():
            images = sorted(Path(p) for p in glob.glob(text) if Path(p).is_file())
            if not images:
                raise BatchError(f"no file matches {text}")
            found += images
        elif path.is_file():
            found.append(path)
        else:
            raise BatchError(f"no such image, folder or pattern: {text}")
    unique: dict[Path, Path] = {}
    for path in found:  # named as the user named them, each file once
        unique.setdefault(path.resolve(), path)
    return list(unique.values())


def frame_count(path: Path) -> int:
    """Number of time points (or pages) of an image without reading its pixels; 1 for PNG/JPEG or no T axis."""
    if path.suffix.lower() not in (".tif", ".tiff"):
        return 1
    import tifffile

    from cellmap.imageio import _FRAME_AXES

    try:
        with tifffile.TiffFile(path) as tif:
            series = tif.series[0]
            sizes = [n for a, n in zip(series.axes, series.shape) if a in _FRAME_AXES and n > 1]
    except Exception as exc:  # an unreadable file fails as analyze would say it, in its own row
        raise BatchError(f"cannot read the planes of {path.name}: {str(exc).splitlines()[0] if str(exc) else exc}")
    if len(sizes) > 1:
        raise BatchError(f"{path.name} has several frame axes; give --frame T")
    return sizes[0] if sizes else 1


def plan_batch(inputs: Sequence[str], *, frame: int | str | None) -> list[BatchItem]:
    """The items of a batch: every image named, and with ``frame="all"`` every frame of each."""
    images = expand_images(inputs)
    names = _folder_names(images)
    items: list[BatchItem] = []
    for path, name in zip(images, names):
        if frame == "all":
            n = frame_count(path)
            items += [BatchItem(path, t if n > 1 else None, f"{name}_t{t:04d}" if n > 1 else name) for t in range(n)]
        else:
            items.append(BatchItem(path, frame, name))
    return items


def check_batch_folder(out_dir: str | os.PathLike, items: Sequence[BatchItem]) -> Path:
    """The batch folder once it is safe to fill: new, empty, or holding only this batch's own outputs (its
    files, the items' subfolders, cellmap's temporaries); anything else is refused before any work."""
    out = Path(out_dir)
    if str(out_dir).strip() == "":
        raise BatchError("the output folder is an empty path; expected a folder name, e.g. -o cellmap-out")
    if out.exists() and not out.is_dir():
        raise BatchError(f"{out} exists and is not a folder; expected a new or empty folder")
    if not out.resolve().parent.is_dir():
        raise BatchError(f"output folder's parent does not exist: {out.resolve().parent}")
    if out.resolve() == Path.cwd().resolve() or out.resolve() in Path.cwd().resolve().parents:
        raise BatchError(f"the output folder {out_dir} is the current folder or contains it: give a new folder")
    own = set(BATCH_FILES) | {item.folder for item in items}
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in own and ".cellmap-tmp-" not in p.name
                         and not p.name.startswith(tuple(f".{n}." for n in BATCH_FILES)))
        if foreign:
            raise BatchError(f"the output folder {out} holds files this batch did not write ({', '.join(foreign[:3])}"
                             f"{' ...' if len(foreign) > 3 else ''}); give a new folder or the one of this batch")
    return out


#: Settings that change how a run goes, not what it gives: a run made with others still counts as done.
RESULT_NEUTRAL_SETTINGS = ("frame", "workers", "cache_dir")


def settings_record(settings) -> dict[str, Any]:
    """The settings that decide the results, as each ``run.json`` records them (:data:`RESULT_NEUTRAL_SETTINGS`
    left out; the frame is the item's)."""
    return _result_settings(json.loads(json.dumps(to_jsonable(dataclasses.asdict(settings)))))


def _result_settings(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in RESULT_NEUTRAL_SETTINGS}


def is_done(item: BatchItem, out_dir: Path, settings) -> bool:
    """Whether ``item``'s outputs are complete and were made from the same image bytes with the same settings."""
    from cellmap.imageio import file_sha256
    from cellmap.pipeline import OUTPUT_FILES

    folder = out_dir / item.folder
    if not all((folder / name).is_file() for name in OUTPUT_FILES):
        return False
    try:
        run = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    recorded = dict(run.get("settings") or {})
    frame = recorded.get("frame")
    return (_result_settings(recorded) == settings_record(settings) and frame == item.frame
            and run.get("inputs", {}).get("image_sha256") == file_sha256(item.image))


def run_batch(items: Sequence[BatchItem], out_dir: str | os.PathLike, settings, *, workers: int = 1,
              argv: Sequence[str] | None = None, progress: bool = True,
              say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Analyse every item not done yet, then write the pooled table, the summary and ``batch.json``.

    Returns the batch summary (also in ``batch.json``): counts, the files written and one row per item.
    """
    from tqdm import tqdm

    from cellmap.pipeline import check_settings_before_work

    say = say or (lambda line: print(line, file=sys.stderr))
    if not items:
        raise BatchError("no images to analyse")
    out = check_batch_folder(out_dir, items)
    check_settings_before_work(settings)
    out.mkdir(exist_ok=True)
    started = time.perf_counter()
    rows: dict[int, dict[str, Any]] = {}
    todo = []
    for k, item in enumerate(items):
        if is_done(item, out, settings):
            rows[k] = _row(item, out, "done before", None, None)
        else:
            todo.append(k)
    if rows:
        say(f"{len(rows)} of {len(items)} images already done with these settings: not redone")
    if todo and settings.pair_map_path is None:
        _warm_pair_data(settings, say)  # a calibration the scene needs runs once, before the images fan out
    with tqdm(total=len(items), initial=len(rows), desc="cellmap analyze", unit="image", file=sys.stderr,
              disable=not progress, dynamic_ncols=True) as bar:
        for k, summary, error in _analyze_all([items[k] for k in todo], todo, out, settings, workers, argv):
            rows[k] = _row(items[k], out, "done" if error is None else "failed", summary, error)
            if error is not None:
                bar.write(f"cellmap analyze: {items[k].image.name}"
                          f"{'' if items[k].frame is None else f' frame {items[k].frame}'}: error: {error}",
                          file=sys.stderr)
            bar.set_postfix_str(items[k].folder[-30:])
            bar.update(1)
    ordered = [rows[k] for k in range(len(items))]
    written = _write_tables(out, items, ordered, settings, argv)
    failed = sum(r["status"] == "failed" for r in ordered)
    return {"n_images": len(items), "n_done_now": sum(r["status"] == "done" for r in ordered),
            "n_done_before": sum(r["status"] == "done before" for r in ordered), "n_failed": failed,
            "n_cells": int(sum(r["n_cells"] or 0 for r in ordered if r["status"] != "failed")),
            "seconds": round(time.perf_counter() - started, 3), "written": [str(p) for p in written],
            "items": ordered}


def _analyze_all(items, keys, out: Path, settings, workers: int, argv):
    """(key, summary, error) for every item, as they finish; in ``workers`` processes when > 1."""
    jobs = [(item, out / item.folder, dataclasses.replace(settings, frame=item.frame), argv) for item in items]
    if workers <= 1 or len(jobs) <= 1:
        for key, job in zip(keys, jobs):
            yield (key, *_analyze_one(*job))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: the parent holds threads (the progress bar's), which a fork would copy half-way
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)),
                             mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_analyze_one, *job): key for key, job in zip(keys, jobs)}
        try:
            for future in as_completed(futures):
                yield (futures[future], *future.result())
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _analyze_one(item: BatchItem, folder: Path, settings, argv) -> tuple[dict | None, str | None]:
    """One image through :func:`cellmap.pipeline.analyze`; an error is returned as its one-line message."""
    from cellmap.pipeline import analyze

    try:
        summary = analyze(item.image, folder, settings, argv=argv, say=lambda line: None)
    except Exception as exc:  # one image failing must not stop the others
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return None, text
    return summary, None


def _warm_pair_data(settings, say) -> None:
    """Find (or calibrate, through the cache) the scene's pair data once in this process."""
    from cellmap.pipeline import find_pair_data, pair_data_request

    find_pair_data(pair_data_request(settings), settings, say=say)


def _row(item: BatchItem, out: Path, status: str, summary: dict | None, error: str | None) -> dict[str, Any]:
    if summary is None and status == "done before":
        summary = json.loads((out / item.folder / "run.json").read_text(encoding="utf-8"))["summary"]
        summary = summary | {"timings": {}}
    summary = summary or {}
    return {"image": str(item.image), "frame": item.frame, "status": status,
            "n_cells": summary.get("n_cells"), "n_influenced": summary.get("n_influenced"),
            "n_isolated": summary.get("n_isolated"), "n_without_psi": summary.get("n_without_psi"),
            "psi_median": summary.get("psi_median"),
            "effective_stress_median_pa": summary.get("effective_stress_median_pa"),
            "pixel_size_um": summary.get("pixel_size_um"), "method": summary.get("method"),
            "seconds": (summary.get("timings") or {}).get("total_s"), "folder": item.folder,
            "warnings": " | ".join(summary.get("warnings") or []), "error": error or ""}


def _write_tables(out: Path, items: Sequence[BatchItem], rows: Sequence[dict], settings, argv) -> list[Path]:
    """The pooled cell table, the summary and batch.json, together (atomically) or not at all."""
    import pandas as pd

    from cellmap.core.atomicio import atomic_paths

    tables = []
    for item, row in zip(items, rows):
        if row["status"] == "failed":
            continue
        cells = pd.read_csv(out / item.folder / "cells.csv")
        cells.insert(0, "frame", pd.array([item.frame] * len(cells), dtype="Int64"))
        cells.insert(0, "image", str(item.image))
        tables.append(cells)
    pooled = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=["image", "frame"])
    summary = pd.DataFrame(list(rows), columns=list(SUMMARY_COLUMNS))
    summary["frame"] = summary["frame"].astype("Int64")
    record = {"command": list(argv) if argv is not None else None, "settings": settings_record(settings),
              "items": [{"image": str(i.image.resolve()), "frame": i.frame, "folder": i.folder} for i in items],
              "n_failed": sum(r["status"] == "failed" for r in rows)}
    paths = [out / name for name in BATCH_FILES]
    with atomic_paths(paths) as (t_cells, t_summary, t_record):
        pooled.to_csv(t_cells, index=False, float_format="%.8g", lineterminator="\n")
        summary.to_csv(t_summary, index=False, float_format="%.6g", lineterminator="\n")
        t_record.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    return paths


def _folder_names(images: Sequence[Path]) -> list[str]:
    """A subfolder name per image: its stem, with its parent folder's name where stems repeat, then a number."""
    stems = [_safe(p.stem) for p in images]
    names = [f"{_safe(p.parent.name)}_{s}" if stems.count(s) > 1 else s for p, s in zip(images, stems)]
    seen: dict[str, int] = {}
    out = []
    for name in names:
        seen[name] = seen.get(name, 0) + 1
        out.append(name if names.count(name) == 1 else f"{name}_{seen[name]}")
    return out


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]", "_", text).strip(".") or "image"


def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")
