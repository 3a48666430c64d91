"""Result files of a run: per-trial CSV, summary JSON, learned tables. Same in both modes."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Sequence

from .referee import RunSummary, TrialRecord
from .tables import atomic_write_text

TRIALS_CSV = "trials.csv"
SUMMARY_JSON = "summary.json"


def trials_csv_text(records: Sequence[TrialRecord]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(TrialRecord.CSV_FIELDS)
    for record in records:
        writer.writerow(record.csv_row())
    return buffer.getvalue()


def read_trials_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def write_run_outputs(out_dir: str | Path, summary: RunSummary, records: Sequence[TrialRecord]) -> None:
    """Write ``trials.csv`` and ``summary.json`` into ``out_dir``, each atomically."""
    out = Path(out_dir)
    atomic_write_text(out / TRIALS_CSV, trials_csv_text(records))
    atomic_write_text(out / SUMMARY_JSON, json.dumps(summary.to_json_dict(), indent=2, sort_keys=True) + "\n")


def learner_table_path(out_dir: str | Path, robot: int) -> Path:
    return Path(out_dir) / f"robot_{robot}_tables.npz"
