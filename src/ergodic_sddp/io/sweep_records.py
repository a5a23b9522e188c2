"""A sweep folder's records and tables: what ``ergodic-sddp sweep --out DIR`` writes and reads back.

Folder layout (all files written atomically, so a kill at any moment leaves only whole files):

    DIR/sweep.json          the axes, the points (key, values, rollouts, seed) in the file's order
    DIR/points/KEY.npz      x, u, K of the solution; mc_ergodic_cost, mc_cost, mc_diverged per rollout
    DIR/points/KEY.json     the point's values, its full problem and its result row (written last:
                            a point counts as finished when its .json exists)
    DIR/table.csv           one row per point (swept keys first, named as in the file), + .parquet
                            when pyarrow is installed

KEY hashes the point's full problem with its rollouts and seed (``sweep_file.point_key``), so a
rerun, even of an edited sweep file, finds every point already in DIR/points. Every record is
checked on read (:class:`~ergodic_sddp.io.store.StoreError`, naming the file).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import re
import zipfile
from pathlib import Path

from .store import StoreError, checked_path, npz_members, read_json

RESULT_COLUMNS = (
    "point",
    "status",
    "error",
    "converged",
    "iterations",
    "solve_seconds",
    "nominal_ergodic_cost",
    "nominal_ergodic_metric",
    "nominal_cost",
    "expected_cost",
    "rollouts",
    "seed",
    "ergodic_cost_mean",
    "ergodic_cost_std",
    "ergodic_cost_median",
    "cost_mean",
    "diverged",
    "worker",
)
# Records written before the ergodic cost had its own name called it "metric"; read under the new names.
RENAMED_COLUMNS = {
    "nominal_metric": "nominal_ergodic_cost",
    "metric_mean": "ergodic_cost_mean",
    "metric_std": "ergodic_cost_std",
    "metric_median": "ergodic_cost_median",
}
KEY_PATTERN = re.compile(r"[0-9a-f]{16}")


def record_name(key: str, suffix: str = ".json") -> str:
    """``points/KEY.json`` (or .npz); a key that is not a point hash is refused: it names a file."""
    if not isinstance(key, str) or not KEY_PATTERN.fullmatch(key):
        raise StoreError(
            f"sweep.json: point key {str(key)[:40]!r} is not a point hash (16 hex digits); "
            "the folder was edited: rerun the sweep into a new folder"
        )
    return f"points/{key}{suffix}"


RECOMPUTE_POINT = "delete it to recompute the point"


def load_record(out: Path, key: str) -> dict | None:
    """The record of point ``key`` in the sweep folder ``out``, or None when there is none.

    Checked on read (:class:`StoreError`, naming the file): JSON of the record's shape, whose
    stored key is the one in its file name (a record copied over another is refused), read
    without following links."""
    path = checked_path(out, record_name(key), "--out")
    if not path.exists():
        return None
    rec = read_json(path)
    row = rec.get("row") if isinstance(rec, dict) else None
    if (
        not isinstance(row, dict)
        or not isinstance(rec.get("problem"), dict)
        or not isinstance(rec.get("values"), dict)
        or any(c not in row for c in ("status", "rollouts"))
    ):
        raise StoreError(
            f"{path}: not a point record (it needs key, values, problem and a row with status and rollouts)",
            RECOMPUTE_POINT,
        )
    if rec.get("key") != key or row.get("point") != key:
        raise StoreError(
            f"{path}: holds the record of point {str(rec.get('key'))[:40]!r}, not of {key}", RECOMPUTE_POINT
        )
    rec["row"] = {RENAMED_COLUMNS.get(k, k): v for k, v in row.items()}
    return rec


def arrays_intact(out: Path, key: str, rec: dict) -> bool:
    """Whether a finished point's arrays are there and whole (read from the headers)."""
    if rec["row"]["status"] == "error":
        return True
    need = {"x", "u", "K"} | ({"mc_cost", "mc_diverged"} if rec["row"]["rollouts"] else set())
    try:
        members = set(npz_members(checked_path(out, record_name(key, ".npz"), "--out")))
    except (StoreError, OSError, ValueError, zipfile.BadZipFile):
        return False
    # points written before the rename hold the ergodic cost as mc_metric
    ergodic = not rec["row"]["rollouts"] or bool(members & {"mc_ergodic_cost", "mc_metric"})
    return need <= members and ergodic


def finished(out: Path, points: list, retry_failed: bool = False, log=print) -> set:
    """Keys of the points whose record and arrays are whole; a damaged, mismatched or incomplete
    point is said in one line and run again (its files are rewritten)."""
    done = set()
    for p in points:
        try:
            rec = load_record(out, p.key)
        except StoreError as exc:
            log(f"{exc.problem} (recomputing it)")
            continue
        if rec is None or (retry_failed and rec["row"]["status"] == "error"):
            continue
        if not arrays_intact(out, p.key, rec):
            log(f"{out / record_name(p.key, '.npz')}: missing or damaged (recomputing the point)")
            continue
        done.add(p.key)
    return done


def store_result(folder, point, result: dict) -> dict:
    """Write a point's arrays, then its record (the record marks the point finished)."""
    if result["arrays"] is not None:
        folder.write_npz(record_name(point.key, ".npz"), **result["arrays"])
    record = {
        "key": point.key,
        "values": point.values,
        "rollouts": point.rollouts,
        "seed": point.seed,
        "problem": point.raw,
        "row": result["row"],
    }
    folder.write_json(record_name(point.key), record)
    return record


def _cell(value):
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    if isinstance(value, float):
        return repr(value)
    return "" if value is None else value


def table_rows(out: Path, sweep) -> list[dict]:
    """The table: one row per point of ``sweep`` that has a whole record, in the file's order."""
    rows = []
    for p in sweep.points:
        with contextlib.suppress(StoreError):  # a damaged record has no row (finished() said so)
            rec = load_record(out, p.key)
            if rec is not None:
                rows.append({**p.values, **{c: rec["row"].get(c) for c in RESULT_COLUMNS}})
    return rows


def write_table(folder, sweep) -> list[Path]:
    rows = table_rows(folder.path, sweep)
    columns = list(sweep.axes) + [c for c in RESULT_COLUMNS if c not in sweep.axes]
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(columns)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in columns])
    written = [folder.write_with("table.csv", lambda fh: fh.write(text.getvalue().encode()))]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return written
    data = {
        c: [json.dumps(r.get(c)) if isinstance(r.get(c), (list, dict)) else r.get(c) for r in rows] for c in columns
    }
    return written + [folder.write_with("table.parquet", lambda fh: pq.write_table(pa.table(data), fh))]


def read_table(out: Path) -> list[dict]:
    """table.csv back as dicts of Python values (numbers, booleans, JSON lists, None)."""
    with open(Path(out) / "table.csv", newline="") as fh:
        return [{k: _parse_cell(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def _parse_cell(text: str):
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def write_manifest(folder, sweep) -> None:
    folder.write_json(
        "sweep.json",
        {
            "sweep_file": str(sweep.path) if sweep.path else None,
            "base": str(sweep.base_path),
            "mode": sweep.mode,
            "axes": sweep.axes,
            "columns": list(sweep.axes) + list(RESULT_COLUMNS),
            "points": [
                {"key": p.key, "values": p.values, "rollouts": p.rollouts, "seed": p.seed} for p in sweep.points
            ],
        },
    )


def error_result(item: dict, message: str, worker: str | None) -> dict:
    row: dict = {c: None for c in RESULT_COLUMNS}
    row.update(
        point=item["key"], status="error", error=message, rollouts=item["rollouts"], seed=item["seed"], worker=worker
    )
    return {"key": item["key"], "row": row, "arrays": None}
