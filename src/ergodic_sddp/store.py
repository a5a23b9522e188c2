"""Atomic result files: a reader sees the old file or the new one, never half of one."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def _atomic(path: Path, write) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path, data) -> None:
    _atomic(Path(path), lambda fh: fh.write(json.dumps(data, indent=2, allow_nan=False).encode()))


def write_npz(path, **arrays) -> None:
    _atomic(Path(path), lambda fh: np.savez(fh, **arrays))
