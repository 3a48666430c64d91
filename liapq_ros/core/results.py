"""Result files of a run: per-trial CSV, summary JSON, learned tables. Same in both modes."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Sequence

from .errors import OutputWriteError, ParameterError
from .referee import RunSummary, TrialRecord
from .tables import AtomicFile, atomic_write_text, remove_stale_temporaries

TRIALS_CSV = "trials.csv"
SUMMARY_JSON = "summary.json"
PLAY_SUMMARY_JSON = "play_summary.json"


def trials_csv_text(records: Sequence[TrialRecord]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TrialRecord.CSV_FIELDS)
    for record in records:
        writer.writerow(record.csv_row())
    return buffer.getvalue()


class TrialsCsvWriter:
    """
    ``trials.csv`` written a row at a time, so a long run does not keep its records.

    The rows go to a temporary file beside ``out_dir/trials.csv`` (temporaries an earlier,
    killed writer left there are removed first); :meth:`commit` makes it ``trials.csv`` at
    once, :meth:`discard` leaves no file. Its rows are those of :func:`trials_csv_text`.
    A file system failure (at creation, at a row, at the commit) raises
    :class:`~liapq_ros.core.errors.OutputWriteError` naming ``trials.csv``, with the
    temporary file already removed; later calls of :meth:`write` and :meth:`commit` then
    raise it again, and :meth:`discard` does nothing.
    """

    def __init__(self, out_dir: str | Path):
        self.path = Path(out_dir) / TRIALS_CSV
        remove_stale_temporaries(self.path)
        self._file = AtomicFile(self.path)
        self._text = io.TextIOWrapper(self._file.handle, encoding="utf-8", newline="")
        self._csv = csv.writer(self._text, lineterminator="\n")
        self.rows = 0
        self.failed: OutputWriteError | None = None
        self._guarded(lambda: self._csv.writerow(TrialRecord.CSV_FIELDS))

    def _guarded(self, action):
        if self.failed is not None:
            raise self.failed
        try:
            return action()
        except OSError as exc:
            self.failed = exc if isinstance(exc, OutputWriteError) else OutputWriteError(self.path, exc)
            self._drop()
            raise self.failed from None

    def write(self, record: TrialRecord) -> None:
        self._guarded(lambda: self._csv.writerow(record.csv_row()))
        self.rows += 1

    def _release(self) -> None:
        if self._text is not None:
            text, self._text = self._text, None
            text.flush()
            text.detach()      # the AtomicFile closes the binary handle, not the wrapper

    def _drop(self) -> None:
        if self._text is not None:
            try:
                self._text.detach()
            except (OSError, ValueError):
                pass
            self._text = None
        self._file.discard()

    def commit(self) -> Path:
        self._guarded(self._release)
        return self._guarded(self._file.commit)

    def discard(self) -> None:
        if self.failed is not None:
            return
        try:
            self._release()
        except OSError:
            pass
        finally:
            self._file.discard()


def read_trials_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def write_run_outputs(out_dir: str | Path, summary: RunSummary, records: Sequence[TrialRecord]) -> None:
    """Write ``trials.csv`` and ``summary.json`` into ``out_dir``, each atomically."""
    atomic_write_text(Path(out_dir) / TRIALS_CSV, trials_csv_text(records))
    write_summary(out_dir, summary)


def write_summary(out_dir: str | Path, summary: RunSummary) -> None:
    """Write ``summary.json`` into ``out_dir`` atomically."""
    atomic_write_text(Path(out_dir) / SUMMARY_JSON, json.dumps(summary.to_json_dict(), indent=2, sort_keys=True) + "\n")


def check_output_dir(out_dir: str | Path) -> Path:
    """
    Make ``out_dir`` (and its parents) and check that a file can be created in it.

    Called before a run starts, so that a result directory that cannot be written (a
    path that names a file, a read-only file system, no permission) is found before any
    learning is done. Raises :class:`~liapq_ros.core.errors.OutputWriteError` naming the
    directory; a full disk is found only when the results are written.
    """
    import tempfile

    directory = Path(out_dir)
    try:
        if directory.exists() and not directory.is_dir():
            import errno
            import os

            raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR), str(directory))
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=directory, prefix=".liapq_write_check."):
            pass
    except OSError as exc:
        raise OutputWriteError(directory, exc) from None
    return directory


def check_out_option(path: str | Path, option: str = "--out") -> Path:
    """
    Check a result directory given on a command line, before a run.

    A path that names an existing file, or a directory that cannot be written, is a
    :class:`ParameterError` of ``option`` (one line, exit 2 in the front ends).
    """
    if Path(path).exists() and not Path(path).is_dir():
        raise ParameterError(option, f"{path} is an existing file; give a directory (it is made if missing)")
    try:
        return check_output_dir(path)
    except OutputWriteError as exc:
        raise ParameterError(option, str(exc)) from None


def write_json(out_dir: str | Path, name: str, data: dict) -> Path:
    """Write ``data`` as ``out_dir/name`` (indented JSON, NaN and infinities as null) atomically."""
    import math

    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in data.items()}
    return atomic_write_text(Path(out_dir) / name, json.dumps(clean, indent=2, sort_keys=True) + "\n")


def learner_table_path(out_dir: str | Path, robot: int) -> Path:
    return Path(out_dir) / f"robot_{robot}_tables.npz"
