"""BOP results CSV: header ``scene_id,im_id,obj_id,score,R,t,time``; R is 9 values row-major, t is 3
values in mm, both space-separated; ``time`` (s) is the same for every row of one image. Written
image by image (ResultsWriter), so a batch run never loses finished results.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import SixdError
from .inout import RESULTS_HEADER, Estimate, ImageKey

# --------------------------------------------------------------------------- results CSV
def _fmt(x: float) -> str:
    return repr(float(x))  # shortest string that round-trips exactly


def format_results_row(scene_id: int, im_id: int, obj_id: int, score: float, R, t,
                       time: float) -> str:
    """One results-CSV line (with newline). R (3, 3) row-major, t (3,) mm, time s."""
    R = np.asarray(R, dtype=np.float64).reshape(9)
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return (f"{int(scene_id)},{int(im_id)},{int(obj_id)},{_fmt(score)},"
            f"{' '.join(map(_fmt, R))},{' '.join(map(_fmt, t))},{_fmt(time)}\n")


def _parse_row(line: str, where: str) -> Estimate:
    parts = line.strip().split(",")
    if len(parts) != 7:
        raise SixdError(f"{where}: malformed results row: expected 7 comma-separated fields "
                        f"({RESULTS_HEADER}), got {len(parts)}: {line.strip()[:80]!r}")
    vec = lambda p: np.array(p.split(), dtype=np.float64)
    vals = []
    for name, p, conv in zip(RESULTS_HEADER.split(","), parts, (int, int, int, float, vec, vec, float)):
        try:
            vals.append(conv(p))
        except ValueError:
            raise SixdError(f"{where}: malformed results row: non-numeric field {name}, "
                            f"got {p.strip()[:60]!r}") from None
        if not np.all(np.isfinite(vals[-1])):
            raise SixdError(f"{where}: malformed results row: non-finite {name}, got {p.strip()[:60]!r}")
    scene_id, im_id, obj_id, score, R, t, time = vals
    if R.size != 9 or t.size != 3:
        raise SixdError(f"{where}: malformed results row: R needs 9 values and t 3, "
                        f"got {R.size} and {t.size}")
    return Estimate(scene_id, im_id, obj_id, score, R.reshape(3, 3), t, time)


def _parse_results_lines(lines: Sequence[str], path: Path,
                          check_times: bool) -> list[tuple[int, Estimate]]:
    """(0-based line index, Estimate) of every row; lines[0] must be the header."""
    if not lines or lines[0].strip().replace(" ", "") != RESULTS_HEADER:
        got = lines[0].strip()[:80] if lines else "an empty file"
        raise SixdError(f"{path}:1: expected the header '{RESULTS_HEADER}', got {got!r}")
    out: list[tuple[int, Estimate]] = []
    times: dict[ImageKey, tuple[float, int]] = {}
    for idx in range(1, len(lines)):
        line = lines[idx]
        if not line.strip():
            continue
        lineno = idx + 1
        est = _parse_row(line, f"{path}:{lineno}")
        if check_times:
            key = (est.scene_id, est.im_id)
            first = times.setdefault(key, (est.time, lineno))
            if first[0] != est.time:
                raise SixdError(f"{path}:{lineno}: time {est.time} differs from {first[0]} on "
                                f"line {first[1]}; all rows of image {key[0]}/{key[1]} must "
                                "share one time")
        out.append((idx, est))
    return out


def read_results(path: str | Path, check_times: bool = True) -> list[Estimate]:
    """Estimates of a BOP results CSV, in file order. SixdError names file and line of a
    malformed row (and, with ``check_times``, of a time differing within one image)."""
    path = Path(path)
    if not path.is_file():
        raise SixdError(f"results file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SixdError(f"cannot read results file {path}: {e}") from None
    return [e for _, e in _parse_results_lines(text.splitlines(), path, check_times)]


PROGRESS_MAGIC = "sixd-results-progress v1"


def progress_path(path: str | Path) -> Path:
    """The progress journal kept beside a results CSV while a run is unfinished."""
    path = Path(path)
    return path.with_name(path.name + ".progress")


def _lock_file(path: Path):
    """An open file holding an exclusive non-blocking lock (fcntl.flock) for the run; a SixdError when
    another run holds it. Where fcntl is missing (Windows) nothing is locked."""
    f = open(path, "a+b")
    try:
        import fcntl
    except ImportError:
        return f
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise SixdError(f"another run is writing {path.name[:-len('.lock')]} (it holds {path}); wait for it "
                        "or write another file") from None
    return f


class ResultsWriter:
    """Appends rows to a BOP results CSV, one image at a time, crash-safe.

    :meth:`write_image` writes all rows of one image with one unbuffered write, fsyncs, then
    appends ``scene im n_rows end_byte`` to a progress journal (``RESULTS.csv.progress``) and
    fsyncs that. A run killed at any moment thus leaves a journal naming only images whose rows
    are all on disk.

    ``resume=True`` continues an existing file: the CSV is cut back to the end of the last
    journaled image (dropping a half-written line and any rows of an unfinished image, which is
    then redone) and :attr:`done` holds the (scene_id, im_id) to skip, including images that got
    no rows (no detection, failed poses). Without a journal (a file from elsewhere, or after
    :meth:`finish`) text after the last newline is cut off together with the other rows of its
    image, and images with rows are done. :attr:`repaired` says what was cut. Without ``resume``
    an existing non-empty file is an error unless ``overwrite=True``. Call :meth:`finish` when
    the run has covered every image: it removes the journal, leaving the plain BOP CSV.
    """

    def __init__(self, path: str | Path, resume: bool = False, overwrite: bool = False,
                 settings: dict | None = None):
        """settings: what produced the rows (mode, objects, detections hash, ...), JSON-serialisable;
        recorded beside the CSV, and a resume with other settings is refused, naming what differs."""
        self.path = Path(path)
        self.progress_path = progress_path(self.path)
        self.settings_path = self.path.with_name(self.path.name + ".settings.json")
        self.done: set[ImageKey] = set()
        self.n_rows_existing = 0  # rows kept from an earlier run
        self.repaired: str | None = None  # what resume cut off, for the user
        exists = self.path.is_file() and self.path.stat().st_size > 0
        if exists and not resume and not overwrite:
            raise SixdError(f"results file {self.path} exists; pass --resume to continue it "
                            "or remove it")
        if not self.path.parent.is_dir():
            raise SixdError(f"folder of results file does not exist: {self.path.parent}")
        if self.path.is_dir():
            raise SixdError(f"--out {self.path} is a folder: give a results file path (r.csv)")
        if not os.access(self.path.parent, os.W_OK):
            raise SixdError(f"cannot write results into {self.path.parent}: give --out in a writable folder")
        self._lock = _lock_file(self.path.with_name(self.path.name + ".lock"))
        try:
            self._open(exists, resume, settings)
        except BaseException:
            self._lock.close()
            raise

    def _open(self, exists: bool, resume: bool, settings: dict | None) -> None:
        if exists and resume and settings is not None:
            self._check_settings(settings)
        journal: list[tuple[ImageKey, int, int]] = []
        if exists and resume:
            journal = self._repair()
        else:
            self._truncate(0)
            self._append(self.path, (RESULTS_HEADER + "\n").encode())
        self._size = self.path.stat().st_size
        # (re)write the journal so that it matches the CSV as it is now
        text = PROGRESS_MAGIC + "\n" + "".join(
            f"{s} {i} {n} {end}\n" for (s, i), n, end in journal)
        tmp = self.progress_path.with_name(self.progress_path.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, self.progress_path)
        self._journal = open(self.progress_path, "ab", buffering=0)
        self._f = open(self.path, "ab", buffering=0)
        if settings is not None:
            self.settings_path.write_text(json.dumps(settings, indent=1, sort_keys=True))

    def _check_settings(self, settings: dict) -> None:
        try:
            old = json.loads(self.settings_path.read_text())
        except (OSError, ValueError):
            return                       # a file from elsewhere or an older run: nothing to compare
        new = json.loads(json.dumps(settings))
        diff = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
        if diff:
            what = "; ".join(f"{k}: {str(old.get(k))[:60]} -> {str(new.get(k))[:60]}" for k in diff)
            raise SixdError(f"{self.path} was written with other settings ({what}); resume it with the same "
                            "settings or write a new file")

    # -- resume
    def _read_journal(self, csv_size: int):
        """Journal entries [((scene, im), n_rows, end_byte)], or None when absent / invalid."""
        try:
            raw = self.progress_path.read_bytes()
        except OSError:
            return None
        lines = raw[: raw.rfind(b"\n") + 1].decode("utf-8", "replace").split("\n")[:-1]
        if not lines or lines[0] != PROGRESS_MAGIC:
            return None
        out = []
        for ln in lines[1:]:
            try:
                s, i, n, end = (int(x) for x in ln.split())
            except ValueError:
                return None
            out.append(((s, i), n, end))
        if out and out[-1][2] > csv_size:
            return None  # the journal is ahead of the CSV: not this file's journal
        return out

    def _repair(self) -> list[tuple[ImageKey, int, int]]:
        raw = self.path.read_bytes()
        journal = self._read_journal(len(raw))
        if journal is not None:
            end = journal[-1][2] if journal else len((RESULTS_HEADER + "\n").encode())
            lines = raw[:end].decode("utf-8", "replace").split("\n")
            ok = end <= len(raw) and lines[-1] == ""
            if ok:
                rows = _parse_results_lines(lines[:-1], self.path, check_times=True)
                ok = len(rows) == sum(n for _, n, _ in journal)
            if ok:
                if end < len(raw):
                    n_cut = raw[end:].count(b"\n") + (not raw.endswith(b"\n"))
                    self.repaired = (f"cut {n_cut} rows of an unfinished image "
                                     f"({len(raw) - end} bytes) after the last finished image")
                    self._truncate(end)
                self.n_rows_existing = len(rows)
                self.done = {key for key, _, _ in journal}
                return journal
            self.repaired = "ignored a progress journal that does not match the file"
        return self._repair_without_journal(raw)

    def _repair_without_journal(self, raw: bytes) -> list[tuple[ImageKey, int, int]]:
        cut = raw.rfind(b"\n") + 1  # bytes after the last newline are a half-written line
        partial = raw[cut:]
        try:
            lines = raw[:cut].decode("utf-8").split("\n")[:-1]
        except UnicodeDecodeError:
            raise SixdError(f"{self.path}: not a text results file; cannot resume") from None
        note = [self.repaired] if self.repaired else []
        if not lines:  # the header itself was cut: start over
            self._truncate(0)
            self._append(self.path, (RESULTS_HEADER + "\n").encode())
            self.repaired = "; ".join(note + ["dropped a half-written header"])
            return []
        rows = _parse_results_lines(lines, self.path, check_times=True)
        offsets = np.cumsum([0] + [len(ln.encode("utf-8")) + 1 for ln in lines])
        if partial:
            # The image of the half-written line is unfinished. Its id is known only when the
            # scene and image fields are complete (two commas); else assume the last image.
            head = partial.decode("utf-8", "replace").split(",")
            key = None
            if len(head) >= 3:
                try:
                    key = (int(head[0]), int(head[1]))
                except ValueError:
                    key = None
            if key is None and rows:
                key = (rows[-1][1].scene_id, rows[-1][1].im_id)
            keep_bytes, n_drop = cut, 0
            while rows and (rows[-1][1].scene_id, rows[-1][1].im_id) == key:
                keep_bytes = int(offsets[rows[-1][0]])
                rows.pop()
                n_drop += 1
            if key is not None and any((e.scene_id, e.im_id) == key for _, e in rows):
                raise SixdError(f"{self.path}: rows of image {key[0]}/{key[1]} are not "
                                "contiguous; cannot resume safely (remove them by hand)")
            self._truncate(keep_bytes)
            note.append("cut a half-written last line"
                        + (f" and {n_drop} earlier rows of its image" if n_drop else "")
                        + (f"; image {key[0]}/{key[1]} will be redone" if key else ""))
            self.repaired = "; ".join(note)
        self.n_rows_existing = len(rows)
        # rebuild the journal from the rows: per image its row count and last byte
        agg: dict[ImageKey, list[int]] = {}
        for idx, e in rows:
            entry = agg.setdefault((e.scene_id, e.im_id), [0, 0])
            entry[0] += 1
            entry[1] = int(offsets[idx + 1])
        journal = sorted(((k, n, end) for k, (n, end) in agg.items()), key=lambda j: j[2])
        self.done = {k for k, _, _ in journal}
        return journal

    # -- low level
    @staticmethod
    def _append(path: Path, data: bytes) -> None:
        with open(path, "ab", buffering=0) as f:
            ResultsWriter._write_all(f, data)

    @staticmethod
    def _write_all(f, data: bytes) -> None:
        view = memoryview(data)
        while view:
            view = view[f.write(view):]
        os.fsync(f.fileno())

    def _truncate(self, n_bytes: int) -> None:
        with open(self.path, "ab") as f:
            f.truncate(n_bytes)
            f.flush()
            os.fsync(f.fileno())

    # -- API
    def write_image(self, scene_id: int, im_id: int, estimates: Sequence[Estimate],
                    time: float | None = None) -> None:
        """Write all rows of image (scene, im) at once, fsync, and journal it as done.

        ``time`` (s) is written on every row; if None, the estimates' own (equal) time is used.
        An empty ``estimates`` writes no row but still marks the image done.
        """
        key = (int(scene_id), int(im_id))
        if key in self.done:
            raise SixdError(f"{self.path}: image {key[0]}/{key[1]} is already in the results")
        if time is None:
            times = {float(e.time) for e in estimates}
            if len(times) > 1:
                raise SixdError(f"estimates of image {key[0]}/{key[1]} have different times "
                                f"{sorted(times)}; pass one time for the image")
            time = times.pop() if times else -1.0
        rows = []
        for e in estimates:
            if (int(e.scene_id), int(e.im_id)) != key:
                raise SixdError(f"estimate of image {e.scene_id}/{e.im_id} passed for image "
                                f"{key[0]}/{key[1]}")
            rows.append(format_results_row(key[0], key[1], e.obj_id, e.score, e.R, e.t, time))
        data = "".join(rows).encode("utf-8")
        if data:
            self._write_all(self._f, data)
            self._size += len(data)
        self._write_all(self._journal, f"{key[0]} {key[1]} {len(rows)} {self._size}\n".encode())
        self.done.add(key)

    def finish(self) -> None:
        """Close and remove the progress journal: the run covered every image (the settings record
        stays beside the CSV, saying what produced it)."""
        self.close()
        for f in (self.progress_path, self.path.with_name(self.path.name + ".lock")):
            try:
                f.unlink()
            except FileNotFoundError:
                pass

    def close(self) -> None:
        for f in (getattr(self, "_f", None), getattr(self, "_journal", None), getattr(self, "_lock", None)):
            if f is not None and not f.closed:
                f.close()                # closing the lock file releases the lock

    def __enter__(self) -> "ResultsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_results(path: str | Path, estimates: Sequence[Estimate], overwrite: bool = True) -> None:
    """Write a whole results CSV, grouping rows by image (each image's own time is kept)."""
    groups: dict[ImageKey, list[Estimate]] = {}
    for e in estimates:
        groups.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    w = ResultsWriter(path, resume=False, overwrite=overwrite)
    try:
        for (s, i), ests in groups.items():
            w.write_image(s, i, ests)
    finally:
        w.close()
    w.finish()


