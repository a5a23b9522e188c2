"""Single files on disk: atomic writes and reads that fail in one line.

Every file is written under a temporary name in its own folder and then renamed over the
target (``os.replace``). A reader therefore sees the old file or the new one, never half of
one, a run killed while writing leaves only a temporary file, and a symbolic link at the
target is replaced by the new file instead of being followed (the file it pointed to is not
touched). Result folders built from these files live in :mod:`ergodic_sddp.io.store`.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import socket
import zipfile
from pathlib import Path

import numpy as np

TMP_SUFFIX = ".ergodic-tmp"  # suffix of our temporary files: a folder's owner removes stale ones


class StoreError(ValueError):
    """A result folder or file that cannot be used; the message is one line for the user."""


# --- atomic files ---------------------------------------------------------------------
def owner_token() -> str:
    """A random token, then who writes: ``token.pid@host`` (parsed by :func:`ergodic_sddp.io.store.owner_alive`)."""
    return f"{secrets.token_hex(4)}.{os.getpid()}@{socket.gethostname()}"


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    For writers that want a file name (matplotlib's animation writer); on an error the
    temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The suffix is kept last: some writers pick the format from it (Pillow for a .gif).
    tmp = path.with_name(f".{path.stem}.{owner_token()}{TMP_SUFFIX}{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)


def atomic_write(path, write) -> None:
    """Write ``path`` atomically: ``write(fh)`` fills a new binary file, which then replaces it."""
    with atomic_path(path) as tmp:
        with open(tmp, "xb") as fh:  # "x": a fresh file, never an existing one or a link's target
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())


def write_text(path, text: str) -> None:
    atomic_write(path, lambda fh: fh.write(text.encode()))


def write_json(path, data) -> None:
    write_text(path, json.dumps(data, indent=2, allow_nan=False))


def write_npz(path, **arrays) -> None:
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


def copy_file(source, path) -> None:
    atomic_write(path, lambda fh: fh.write(Path(source).read_bytes()))


# --- safe reads -----------------------------------------------------------------------
def read_json(path):
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StoreError(f"{path}: unreadable ({reason(exc)}); delete it or use another folder") from None


def read_npz(path, keys=None) -> dict:
    """All arrays of an ``.npz`` file (or ``keys`` of them), without pickles; a damaged file is one line."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in (keys or ()) if k not in d.files]
            if missing:
                raise StoreError(f"{path}: lacks {', '.join(missing)}; delete it to recompute")
            return {k: d[k] for k in (keys or d.files)}
    except StoreError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as exc:
        raise StoreError(f"{path}: empty, truncated or not an .npz file ({reason(exc)}); "
                         "delete it to recompute") from None


def reason(exc) -> str:
    text = getattr(exc, "strerror", None) or str(exc)
    return text.splitlines()[0] if text else type(exc).__name__


def digest(data) -> str:
    """A short hash of JSON-able ``data``: floats enter exactly (0.3 and 0.30001 differ)."""
    text = json.dumps(data, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
