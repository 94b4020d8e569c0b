"""The campaign table (CSV appended row by row, or Parquet rewritten atomically).

Its markdown summary, which reads the campaign's spec too, is :func:`rti_tube.studies.campaign.summarize`.
"""

from __future__ import annotations

import csv
import fcntl
import io
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .campaign_case import LIMIT_NAMES
from ..errors import SettingsError

__all__ = ["COLUMNS", "COLUMN_NAMES", "CampaignTable", "read_table"]

_S, _I, _F, _B = "str", "int", "float", "bool"
#: The table's columns and types, in order (every row has all of them; empty = not applicable).
#: ``plant`` is a JSON object of the plant perturbations, ``x0_offset`` and ``noise_std`` JSON lists.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("case_id", _S), ("case_index", _I), ("sample", _I), ("scenario", _S), ("controller", _S),
    ("plant", _S), ("disturbance_scale", _F), ("x0_offset", _S), ("noise_std", _S), ("noise_seed", _I),
    ("attack", _S), ("finished", _B), ("diverged_at_s", _F), ("error", _S),
    ("max_abs_error", _F), ("rms_error", _F), ("final_abs_error", _F), ("max_abs_error_after_mpc", _F),
    ("mpc_ticks", _I), ("input_effort", _F), ("max_abs_input", _F), ("saturation_count", _I),
    *((f"viol_{k}_{w}", t) for k in LIMIT_NAMES for w, t in (("count", _I), ("worst", _F))), ("violations", _I),
    ("tube_c_min", _F), ("tube_c_max", _F), ("alpha_min", _F), ("alpha_max", _F),
    ("tube_promise_max", _F), ("tube_promise_broken", _I),
    ("tick_median_ms", _F), ("tick_p99_ms", _F), ("feedback_max_ms", _F), ("qp_iter_max", _I), ("qp_failures", _I),
    ("wall_s", _F), ("setup_cached", _B), ("worker", _S), ("pid", _I),
)
COLUMN_NAMES = tuple(c for c, _ in COLUMNS)
#: Columns added after the first tables were written: a table without them is read (the values
#: empty) and appended to in its own layout.
LATER_COLUMNS = frozenset({"attack", "tube_promise_max", "tube_promise_broken"})


def _known_layout(header: Sequence[str]) -> bool:
    """``header`` is this version's columns, or an earlier version's (the same without some later columns)."""
    return tuple(header) == tuple(c for c in COLUMN_NAMES if c in set(header)) and \
        set(COLUMN_NAMES) - set(header) <= LATER_COLUMNS and set(header) <= set(COLUMN_NAMES)


def _to_text(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    return str(v)


def _from_text(s: str, kind: str) -> Any:
    if s == "":
        return None
    if kind == _I:
        return int(s)
    if kind == _F:
        return float(s)
    if kind == _B:
        return s == "true"
    return s


class CampaignTable:
    """The campaign's table: read existing rows, append new ones (CSV per row, Parquet rewritten atomically)."""

    def __init__(self, path: Path, *, parquet_flush_s: float = 2.0) -> None:
        self.path = path
        self.parquet = path.suffix == ".parquet"
        self.flush_s = parquet_flush_s
        self.truncated_bytes = 0
        path.parent.mkdir(parents=True, exist_ok=True)
        lock_path = path.with_name(path.name + ".lock") if self.parquet else path
        self._lockf = open(lock_path, "a+b")  # noqa: SIM115 - held for the campaign
        try:
            fcntl.flock(self._lockf, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._lockf.close()
            raise SettingsError(f"another campaign is writing {str(path)!r}.") from None
        if self.parquet:
            self.rows = read_table(path) if path.exists() else []
            self._dirty, self._last = False, time.monotonic()
        else:
            self.rows = self._read_csv_repair()
            self._f = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115
            self.columns: tuple[str, ...] = COLUMN_NAMES
            if path.stat().st_size == 0:
                self._write_line(COLUMN_NAMES)
            else:
                with open(path, newline="", encoding="utf-8") as f:
                    self.columns = tuple(next(csv.reader(f)))

    def _read_csv_repair(self) -> list[dict[str, Any]]:
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            keep = data.rfind(b"\n") + 1
            self.truncated_bytes = len(data) - keep
            os.truncate(self.path, keep)
        return read_table(self.path) if self.path.stat().st_size else []

    def _write_line(self, values: Sequence[str]) -> None:
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerow(values)
        self._f.write(buf.getvalue())
        self._f.flush()
        os.fsync(self._f.fileno())

    @property
    def case_ids(self) -> set[str]:
        return {r["case_id"] for r in self.rows}

    def append(self, row: Mapping[str, Any]) -> None:
        full = {k: row.get(k) for k in COLUMN_NAMES}
        self.rows.append(full)
        if self.parquet:
            self._dirty = True
            if time.monotonic() - self._last >= self.flush_s:
                self._write_parquet()
        else:
            self._write_line([_to_text(full[k]) for k in self.columns])

    def _write_parquet(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {_S: pa.string(), _I: pa.int64(), _F: pa.float64(), _B: pa.bool_()}
        schema = pa.schema([(c, types[t]) for c, t in COLUMNS])
        tab = pa.Table.from_pylist(self.rows, schema=schema)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        pq.write_table(tab, tmp)
        os.replace(tmp, self.path)
        self._dirty, self._last = False, time.monotonic()

    def close(self) -> None:
        if self.parquet:
            if self._dirty:
                self._write_parquet()
        else:
            self._f.close()
        self._lockf.close()


def read_table(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of a campaign table (CSV or Parquet), typed; a truncated last CSV line is ignored."""
    p = Path(path)
    if p.suffix == ".parquet":
        try:
            import pyarrow.parquet as pq
        except ImportError:
            raise SettingsError("Parquet tables need pyarrow (pip install pyarrow); use a .csv table.") from None
        rows = pq.read_table(p).to_pylist()
        if rows and (set(rows[0]) - set(COLUMN_NAMES) or set(COLUMN_NAMES) - set(rows[0]) - LATER_COLUMNS):
            raise SettingsError(f"table {str(p)!r} has other columns than this version writes; use another --out.")
        return [{k: r.get(k) for k in COLUMN_NAMES} for r in rows]
    text = p.read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    lines = list(csv.reader(io.StringIO(text)))
    if not lines:
        return []
    header = tuple(lines[0])
    if not _known_layout(header):
        raise SettingsError(f"table {str(p)!r} has other columns than this version writes; use another --out.")
    kind = dict(COLUMNS)
    kinds = [kind[c] for c in header]
    out = []
    for n, line in enumerate(lines[1:], start=2):
        if len(line) != len(header):
            raise SettingsError(f"table {str(p)!r} line {n} has {len(line)} fields, expected {len(header)}.")
        row = dict.fromkeys(COLUMN_NAMES)
        row.update({k: _from_text(s, t) for k, s, t in zip(header, line, kinds)})
        out.append(row)
    return out
