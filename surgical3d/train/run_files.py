"""Files every training run keeps in its RUN folder, shared by the geometry finetune and the
policy trainer: ``metrics.csv`` written one flushed row at a time and trimmed back to the
last checkpoint on resume, and starting a run over."""

from __future__ import annotations

import csv
import io
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from ..dataset.layout import atomic_write


def trim_metrics(path: Path, fields: Sequence[str], step: int) -> None:
    """Keep the header and the complete rows of steps <= ``step`` (the checkpoint's): rows of
    steps a killed run did past its last checkpoint are redone, so they must go."""
    header = ",".join(fields)
    try:
        # Bytes, not read_text: its newline translation would hide the csv module's \r\n.
        lines = path.read_bytes().decode().split("\r\n")[:-1] if step > 0 else []  # the last is unterminated
    except (FileNotFoundError, UnicodeDecodeError):
        lines = []
    keep = [header]
    for line in lines[1:] if lines and lines[0] == header else []:
        head = line.split(",", 1)[0]
        if head.isdigit() and int(head) <= step:
            keep.append(line)
    atomic_write(path, "".join(f"{line}\r\n" for line in keep))


class MetricsLog:
    """RUN/metrics.csv, one complete row per write (flushed, so a killed run loses no row)."""

    def __init__(self, path: Path, fields: Sequence[str]):
        self.fields = list(fields)
        self.file = open(path, "a", newline="")  # closed by close()

    def append(self, row: dict[str, Any]) -> None:
        buf = io.StringIO()
        csv.DictWriter(buf, fieldnames=self.fields).writerow(row)
        self.file.write(buf.getvalue())
        self.file.flush()

    def close(self) -> None:
        self.file.close()


def remove_run_files(out: Path, names: Iterable[str]) -> None:
    """Delete the named files (or folders) of a run, to start it over."""
    for name in names:
        p = out / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)
