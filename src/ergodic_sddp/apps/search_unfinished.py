"""What an interrupted ``ergodic-sddp search`` had finished, kept in its folder for the rerun to continue.

A search builds its whole result set in a staging folder and switches to it at the end
(``store.Folder.switch``); until then the folder keeps the set it held before, or none (it is then
marked incomplete). What the search finishes on the way is written at once, beside that set:

    unfinished/inputs.json          the search file as read, --trials and the code's versions
    unfinished/runs/<method>.npz    a method's single search (the format of runs/<method>.npz) ...
    unfinished/runs/<method>.json   ... and its summary, written after it: the search is kept
    unfinished/trials/A-B.npz       the Monte Carlo's trials A to B - 1 (the format of trials.npz),
                                    written every CHUNK_SECONDS, when the Monte Carlo ends, and when
                                    it is interrupted

A rerun of the same command (the same file, the same --trials, the same code) reads them instead of
running them again: each trial's numbers depend only on the file and its index (``trials``), so the
result set is that of a run that was never interrupted. Other inputs are refused while the folder
keeps finished work (``--force`` discards it), as ``reproduce`` refuses another configuration. The
switch to the finished result set removes the folder ``unfinished/``. Damaged files are run again.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import numpy as np

from ..io.store import Folder, StoreError, read_json, read_npz
from ..target_search import trials as mc
from .search_records import RUN_KEYS, check_run

FOLDER = "unfinished"
FORMAT = 1
CHUNK_SECONDS = 10.0  # finished trials are written at least this often while the Monte Carlo runs
_CHUNK = re.compile(r"unfinished/trials/(\d+)-(\d+)\.npz")
_PLAN_PARTS = ("trial", "status", "iterations")
# what a kept summary must hold (SearchResult.summary and the seconds it took: search.json's runs)
_SUMMARY = {"method", "success", "failure", "time_to_localise", "localised_step", "solves", "plans_converged"}
_SUMMARY |= {"ergodic_metric", "seconds"}


def inputs(spec, trials: int) -> dict:
    """Everything a search's numbers depend on: the file as read (``spec.raw``), the content of the
    files it reads (an information map's picture, a user model's module: ``sweep_file.input_digest``),
    --trials and the versions of the code that computes them (not --workers: a trial's numbers are
    the same for any), as JSON reads them back."""
    from ..io.sweep_file import input_digest
    from .study import code_versions

    files = input_digest(spec.raw, Path(spec.path).parent) if spec.path is not None else ""
    record = {"format": FORMAT, "file": _plain(spec.raw), "files": files, "trials": int(trials)}
    record["versions"] = code_versions()
    return json.loads(json.dumps(record))


def _plain(value):
    """``value`` (parsed TOML) in JSON's types: a date or a non-finite number as its text."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value if value is None or isinstance(value, (str, int, float, bool)) else str(value)


def _flat(table, prefix: str = "") -> dict:
    """{"section.key": value} of a parsed TOML file (anything else: nothing)."""
    out: dict = {}
    for key, value in (table if isinstance(table, dict) else {}).items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def differences(old: dict, new: dict) -> list[str]:
    """What differs between two :func:`inputs`, in the user's terms (keys of the file, --trials)."""
    if not isinstance(old, dict):
        return ["the record of its inputs (unreadable)"]
    before, after = _flat(old.get("file")), _flat(new["file"])
    changed = sorted(k for k in set(before) | set(after) if before.get(k) != after.get(k))
    if old.get("trials") != new["trials"]:
        changed.append(f"--trials ({old.get('trials')} then, {new['trials']} now)")
    if old.get("files") != new["files"]:
        changed.append("the content of a file it reads (an information map, a user model)")
    if old.get("versions") != new["versions"]:
        changed.append("the versions of ergodic_sddp, jax or numpy")
    if old.get("format") != new["format"]:
        changed.append("the format of its files")
    return changed


class Unfinished:
    """The finished work of an interrupted search in the open search folder ``folder`` (its lock held)."""

    def __init__(self, folder: Folder, inputs: dict, force: bool = False, log=print):
        self.folder, self.inputs, self.log = folder, inputs, log
        self._pending: list = []  # finished trials not written yet (one_trial's dicts, in order)
        self._written = time.perf_counter()
        name = f"{FOLDER}/inputs.json"
        old = self._read(name)
        if old != inputs:
            if self.kept_files() and not force:
                raise StoreError(
                    f"--out: {folder.path} holds what an interrupted search of other inputs had finished "
                    f"(differs in: {', '.join(differences(old, inputs))}); rerun that search to finish it, "
                    "use another --out or pass --force to discard it"
                )
            self.discard()
            folder.write_json(name, inputs)

    # -- reading -------------------------------------------------------------------
    def _read(self, name: str):
        if not self.folder.has(name):
            return None
        try:
            return read_json(self.folder.path_of(name))
        except StoreError:
            return None

    def kept_files(self) -> list[str]:
        """The finished work this folder keeps (its single searches and trials), by name."""
        prefix = f"{FOLDER}/"
        return [
            n for n in self.folder.files if n.startswith(prefix) and n != f"{FOLDER}/inputs.json" and self.folder.has(n)
        ]

    def discard(self) -> None:
        """Remove every file and folder of ``unfinished/`` (files the store wrote, nothing else)."""
        self.folder.remove_under(FOLDER)

    # -- single searches -----------------------------------------------------------
    def run(self, method: str, info: dict) -> tuple[dict, Path] | None:
        """(summary, path of its npz) of ``method``'s single search when it is kept whole, else None."""
        stem = f"{FOLDER}/runs/{method}"
        summary = self._read(f"{stem}.json")
        if summary is None or not self.folder.has(f"{stem}.npz"):
            return None
        path = self.folder.path_of(f"{stem}.npz")
        try:
            if not (isinstance(summary, dict) and _SUMMARY <= summary.keys() and summary["method"] == method):
                raise StoreError(f"{self.folder.path_of(f'{stem}.json')}: not the summary of {method}'s search")
            if not all(isinstance(summary[k], (int, float)) for k in ("seconds", "solves")):
                raise StoreError(f"{self.folder.path_of(f'{stem}.json')}: seconds and solves must be numbers")
            check_run(path, read_npz(path, RUN_KEYS + ("explored",)), info, "")
        except StoreError as exc:
            self.log(f"{exc}: {method}'s search is run again")
            return None
        return summary, path

    def keep_run(self, method: str, summary: dict, npz: Path) -> None:
        """Keep ``method``'s finished single search (``npz``, written by search_run._save_run)."""
        stem = f"{FOLDER}/runs/{method}"
        self.folder.write_with(f"{stem}.npz", lambda fh: fh.write(Path(npz).read_bytes()))
        self.folder.write_json(f"{stem}.json", summary)

    # -- the Monte Carlo's trials --------------------------------------------------
    def trials(self, methods, trials: int) -> tuple[dict | None, int]:
        """(the monte_carlo dict of trials 0 to n - 1, n): the kept trials in order from trial 0, up to
        the first one no whole file holds (of two files from one trial, the longer whole one)."""
        chunks: dict = {}
        for name in self.folder.files:
            match = _CHUNK.fullmatch(name)
            if match and int(match.group(2)) > int(match.group(1)) and self.folder.has(name):
                chunks.setdefault(int(match.group(1)), []).append((int(match.group(2)), name))
        parts, n = [], 0
        while n < trials:
            for end, name in sorted(chunks.get(n, []), reverse=True):
                part = None if end > trials else self._chunk(name, methods, n, end)
                if part is not None:
                    parts.append(part)
                    n = end
                    break
            else:
                break
        return (mc.concatenate(parts, methods) if parts else None), n

    def _chunk(self, name: str, methods, start: int, end: int) -> dict | None:
        """The trials of one file, checked (shapes, codes, plans inside its trials); None if damaged."""
        path = self.folder.path_of(name)
        keys = [f"{what}_{m}" for m in methods for what in ("time", "success", "failure")]
        keys += [f"plan_{part}_{m}" for m in methods for part in _PLAN_PARTS]
        try:
            arrays = read_npz(path, keys)
            out = from_arrays(arrays, methods)
            n = end - start
            for m in methods:
                times, plans = out["times"][m], out["plans"][m]
                if not (times.shape == out["success"][m].shape == out["failure"][m].shape == (n,)):
                    raise ValueError(f"expected {n} trials per method, got {times.shape}")
                if np.isnan(times).any() or (times < 0).any():
                    raise ValueError("times to localise must be >= 0 (inf: not localised)")
                if ((out["failure"][m] < 0) | (out["failure"][m] >= len(mc.FAILURES))).any():
                    raise ValueError("failure codes out of range")
                if len({plans[p].shape for p in _PLAN_PARTS}) != 1 or plans["trial"].ndim != 1:
                    raise ValueError("plan arrays of different lengths")
                if ((plans["trial"] < start) | (plans["trial"] >= end)).any():
                    raise ValueError(f"plans of trials outside {start} to {end - 1}")
        except (StoreError, ValueError, TypeError) as exc:
            self.log(f"{path}: damaged ({str(exc).splitlines()[0]}): trials {start + 1} and after are run again")
            return None
        return out

    def trial_done(self, t: int, part: dict) -> None:
        """Trial ``t`` finished (``trials.one_trial``'s dict of it; trials come in order): written with
        the others every CHUNK_SECONDS."""
        self._pending.append((t, part))
        if time.perf_counter() - self._written >= CHUNK_SECONDS:
            self.write_trials()

    def write_trials(self) -> None:
        """Write the finished trials not written yet (one file, named by their range)."""
        if not self._pending:
            return
        pending = list(self._pending)
        start, parts = pending[0][0], [part for _, part in pending]
        name = f"{FOLDER}/trials/{start:06d}-{pending[-1][0] + 1:06d}.npz"
        self.folder.write_npz(name, **to_arrays(mc.concatenate(parts, list(parts[0]["times"]))))
        del self._pending[: len(pending)]
        self._written = time.perf_counter()


def to_arrays(out: dict) -> dict:
    """trials.npz's arrays of a monte_carlo dict: per method the times, successes and failure codes
    (index into FAILURES) per trial, and one entry per plan of every trial: its trial, Status code
    and iterations."""
    arrays = {}
    for m in out["times"]:
        arrays.update(
            {f"time_{m}": out["times"][m], f"success_{m}": out["success"][m], f"failure_{m}": out["failure"][m]}
        )
        arrays.update({f"plan_{key}_{m}": v for key, v in out["plans"][m].items()})
    return arrays


def from_arrays(arrays: dict, methods) -> dict:
    """The monte_carlo dict (without "results") of :func:`to_arrays`'s arrays."""
    number = lambda a, kind: np.asarray(a) if np.asarray(a).dtype.kind in kind else _wrong(a)
    return {
        "times": {m: number(arrays[f"time_{m}"], "f").astype(float) for m in methods},
        "success": {m: number(arrays[f"success_{m}"], "b") for m in methods},
        "failure": {m: number(arrays[f"failure_{m}"], "iu").astype(np.int64) for m in methods},
        "plans": {m: {p: number(arrays[f"plan_{p}_{m}"], "iu").astype(np.int64) for p in _PLAN_PARTS} for m in methods},
    }


def _wrong(a):
    raise ValueError(f"unexpected array type {np.asarray(a).dtype}")
