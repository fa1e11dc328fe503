"""Trial records as JSON lines, appended one per trial so an interrupted run resumes where it stopped."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

RECORDS = "records.jsonl"
RUN = "run.json"


class SettingMismatch(RuntimeError):
    """The output directory holds records made under another setting."""


class RecordStore:
    """`DIR/records.jsonl` (one record per finished trial) and `DIR/run.json` (the setting)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.path = self.root / RECORDS

    def open(self, setting: dict[str, Any], fresh: bool = False, checked: tuple[str, ...] | None = None) -> list[dict[str, Any]]:
        """Start or resume: returns the records already done. A directory made under another
        setting (the `checked` keys: policy, deployment mode, ...) is refused rather than mixed,
        unless `fresh`."""
        self.root.mkdir(parents=True, exist_ok=True)
        run = self.root / RUN
        if fresh:
            self.path.unlink(missing_ok=True)
        elif run.is_file() and self.path.is_file():
            old = json.loads(run.read_text())
            differ = sorted(k for k in (checked or tuple(setting)) if old.get(k) != setting.get(k))
            if differ:
                raise SettingMismatch(f"{self.root} holds records made with other {', '.join(differ)}; "
                                      "use another --out, or --fresh to start over")
        run.write_text(json.dumps(setting, indent=2, sort_keys=True))
        return self.load()

    def load(self) -> list[dict[str, Any]]:
        """The complete records; a last line cut short by a kill is dropped (and the file mended).
        A published directory's `records.jsonl.gz` is read when there is no `records.jsonl`."""
        packed = self.path.with_name(RECORDS + ".gz")
        if not self.path.is_file() and packed.is_file():
            import gzip

            with gzip.open(packed, "rt") as f:
                return [json.loads(line) for line in f if line.strip()]
        if not self.path.is_file():
            return []
        records, good = [], 0
        with self.path.open("rb") as f:
            for line in f:
                try:
                    records.append(json.loads(line))
                except ValueError:
                    break
                if not line.endswith(b"\n"):
                    records.pop()
                    break
                good += len(line)
        if good != self.path.stat().st_size:
            with self.path.open("r+b") as f:
                f.truncate(good)
        return records

    def append(self, record: dict[str, Any]) -> None:
        """Write one record durably (a kill after this returns never loses it)."""
        with self.path.open("a") as f:
            f.write(json.dumps(record, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
