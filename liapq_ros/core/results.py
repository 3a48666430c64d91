"""Result files of a run: per-trial CSV, summary JSON, learned tables. Same in both modes."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Sequence

from .referee import RunSummary, TrialRecord
from .tables import AtomicFile, atomic_write_text, remove_stale_temporaries

TRIALS_CSV = "trials.csv"
SUMMARY_JSON = "summary.json"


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
    """

    def __init__(self, out_dir: str | Path):
        path = Path(out_dir) / TRIALS_CSV
        remove_stale_temporaries(path)
        self._file = AtomicFile(path)
        self._text = io.TextIOWrapper(self._file.handle, encoding="utf-8", newline="")
        self._csv = csv.writer(self._text, lineterminator="\n")
        self._csv.writerow(TrialRecord.CSV_FIELDS)
        self.rows = 0

    def write(self, record: TrialRecord) -> None:
        self._csv.writerow(record.csv_row())
        self.rows += 1

    def _release(self) -> None:
        if self._text is not None:
            self._text.flush()
            self._text.detach()      # the AtomicFile closes the binary handle, not the wrapper
            self._text = None

    def commit(self) -> Path:
        self._release()
        return self._file.commit()

    def discard(self) -> None:
        try:
            self._release()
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


def learner_table_path(out_dir: str | Path, robot: int) -> Path:
    return Path(out_dir) / f"robot_{robot}_tables.npz"
