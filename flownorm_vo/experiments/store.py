"""Results store: one JSON file per run written by its worker, an index gathered by the client.

Layout of an experiment folder::

    OUT/store/<run_id>.json   one row per run (written atomically by the worker)
    OUT/results.jsonl         index of all rows (written by the client only)
    OUT/results.csv           the same, flat columns, for spreadsheets

Why this layout: workers of a process pool or a Dask cluster never write the same file,
so they need no locks; a row appears whole or not at all (write to a temporary name,
then ``os.replace``); the index is rebuilt from the row files, so a crashed client loses
nothing.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from flownorm_vo.errors import InputError

# Flat columns of results.csv (the JSON rows hold everything).
CSV_COLUMNS = (
    "run_id", "spec_hash", "run_hash", "dataset", "method", "flow_source", "skip",
    "repetition", "seed", "status", "error", "e_align", "e_scale", "e_rot_deg", "e_rmse",
    "ate_rmse", "ate_percent", "scale_drift", "kf_e_align", "kf_ate_percent",
    "kf_scale_drift", "losses", "resets", "lost", "frames", "frames_tracked",
    "keyframes", "fps", "wall_time_s", "rmse_rise", "out_dir",
)


def _json_safe(v: Any) -> Any:
    """inf/NaN → strings "inf"/"nan" so the JSON is strict; numpy scalars → Python."""
    if hasattr(v, "item") and not isinstance(v, (list, dict, str)):
        try:
            v = v.item()
        except (TypeError, ValueError):
            return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return str(v)


def as_float(v: Any) -> float:
    """A stored number back as float ("inf", None and bad values → inf / NaN)."""
    if v is None or v == "":
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as strict JSON so readers never see a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(_json_safe(data), indent=1, allow_nan=False))
    os.replace(tmp, path)


class ResultStore:
    """The rows of one experiment folder (see the module docstring for the layout)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.rows_dir = self.root / "store"

    def row_path(self, run_id: str) -> Path:
        return self.rows_dir / f"{run_id}.json"

    def get(self, run_id: str) -> dict[str, Any] | None:
        """The stored row of ``run_id``, or None when absent or unreadable."""
        p = self.row_path(run_id)
        try:
            return json.loads(p.read_text())
        except (OSError, json.JSONDecodeError):
            return None

    def put(self, row: dict[str, Any]) -> Path:
        """Write one row (what a worker does at the end of its run)."""
        p = self.row_path(str(row["run_id"]))
        write_json_atomic(p, row)
        return p

    def is_done(self, run_id: str, run_hash: str, retry_failed: bool = False) -> bool:
        """Resume test: a row with the same run hash exists (and is not failed, if asked)."""
        row = self.get(run_id)
        if row is None or row.get("run_hash") != run_hash:
            return False
        return not (retry_failed and row.get("status") != "finished")

    def rows(self) -> list[dict[str, Any]]:
        """All readable rows, sorted by run id."""
        if not self.rows_dir.is_dir():
            return []
        out = []
        for p in sorted(self.rows_dir.glob("*.json")):
            try:
                out.append(json.loads(p.read_text()))
            except (OSError, json.JSONDecodeError):
                continue  # a row being replaced right now; the next index picks it up
        return out

    def write_index(self, keep: Iterable[str] | None = None) -> Path:
        """Gather the rows into ``results.jsonl`` + ``results.csv``; returns the jsonl path.

        keep: only these run ids (the current grid); None keeps every row in the store.
        """
        keep_set = set(keep) if keep is not None else None
        rows = [r for r in self.rows() if keep_set is None or r.get("run_id") in keep_set]
        jsonl = self.root / "results.jsonl"
        tmp = jsonl.with_name(".results.jsonl.tmp")
        with open(tmp, "w") as f:
            for r in rows:
                f.write(json.dumps(_json_safe(r), allow_nan=False) + "\n")
        os.replace(tmp, jsonl)
        csv_path = self.root / "results.csv"
        tmp_csv = csv_path.with_name(".results.csv.tmp")
        with open(tmp_csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(CSV_COLUMNS), extrasaction="ignore")
            w.writeheader()
            for r in rows:
                w.writerow(flat_row(r))
        os.replace(tmp_csv, csv_path)
        return jsonl


def flat_row(row: dict[str, Any]) -> dict[str, Any]:
    """The CSV view of a row: metrics lifted to the top, lists reduced to counts."""
    flat = {k: v for k, v in row.items() if not isinstance(v, (dict, list))}
    for k, v in (row.get("metrics") or {}).items():
        flat.setdefault(k, v)
    if isinstance(row.get("resets"), list):
        flat["resets"] = len(row["resets"])
    return flat


def load_rows(path: str | Path) -> list[dict[str, Any]]:
    """Rows from an experiment folder, its results.jsonl, or a skip-sweep results.csv."""
    p = Path(path)
    if p.is_dir():
        jsonl = p / "results.jsonl"
        if jsonl.is_file():
            return load_rows(jsonl)
        rows = ResultStore(p).rows()
        if not rows:
            raise InputError(p, "no results.jsonl and no store/*.json rows in this folder")
        return rows
    if not p.is_file():
        raise InputError(p, "results file not found")
    if p.suffix == ".jsonl":
        rows = []
        for i, line in enumerate(p.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise InputError(p, f"invalid JSON ({exc.msg})", line=i) from exc
        return rows
    if p.suffix == ".csv":
        with open(p, newline="") as f:
            reader = csv.DictReader(f)
            need = {"dataset", "method", "skip", "e_align"}
            if not need <= set(reader.fieldnames or ()):
                raise InputError(p, f"not a skip-sweep results.csv (needs columns "
                                 f"{', '.join(sorted(need))})", line=1)
            return [dict(r) for r in reader]
    raise InputError(p, "expected an experiment folder, results.jsonl or results.csv")
