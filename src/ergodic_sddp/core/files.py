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
import stat
import zipfile
from pathlib import Path

import numpy as np

from .checks import printable
from .cleanup import removed_on_abort
from .resources import check_fits, size_text

TMP_SUFFIX = ".ergodic-tmp"  # suffix of our temporary files: a folder's owner removes stale ones


class StoreError(ValueError):
    """A result folder or file that cannot be used; the message is one line for the user: the
    ``problem``, then the ``advice`` (what to do about it), when there is one."""

    def __init__(self, problem: str, advice: str = ""):
        problem, advice = printable(problem), printable(advice)  # a path or value with a line break: one line
        super().__init__(f"{problem}; {advice}" if advice else problem)
        self.problem, self.advice = problem, advice

    def advised(self, advice: str) -> "StoreError":
        """The same problem with other advice (for a caller that can do something else about it, as
        ``plot``, which cannot recompute); an error without advice is returned as it is."""
        return StoreError(self.problem, advice) if self.advice else self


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
    with removed_on_abort(tmp):  # also by a process ended before this block's end (core.cleanup)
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
def regular_file(path, label: str | None = None) -> Path:
    """``path`` when it is a regular file (a link to one included); a FIFO, a device or a folder is
    refused with one line (:class:`StoreError`), so that opening an input never blocks forever or
    reads without end. ``label`` names the input in the user's terms."""
    path = Path(path)
    where = f"{label}: {path}" if label else str(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise StoreError(f"{where} does not exist") from None
    except OSError as exc:
        raise StoreError(f"{where}: {reason(exc)}") from None
    if not stat.S_ISREG(mode):
        kind = (
            "a folder" if stat.S_ISDIR(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode) else "not a regular file"
        )
        raise StoreError(f"{where} is {kind}; give a regular file")
    return path


def read_json(path):
    path = regular_file(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise StoreError(f"{path}: unreadable ({reason(exc)})", "delete it or use another folder") from None


# A compressed member may inflate to at most this many times its stored size once it is past
# INFLATE_FREE bytes: ergodic-sddp writes its arrays uncompressed, and a member that claims more
# is a decompression bomb or a damaged file.
INFLATE_RATIO = 100
INFLATE_FREE = 64 * 2**20


def npz_members(path) -> dict:
    """``{name: (shape, dtype)}`` of an ``.npz`` file's arrays, read from the zip directory and the
    ``.npy`` headers only, before any array is inflated. Refused (:class:`StoreError`): a member
    whose header declares more bytes than the member holds, one that inflates past
    :data:`INFLATE_RATIO` (beyond :data:`INFLATE_FREE`), and arrays that together would not fit in
    the memory available."""
    path = regular_file(path)
    members, total = {}, 0
    with zipfile.ZipFile(path) as zf:
        for info in zf.infolist():
            if not info.filename.endswith(".npy"):
                continue
            if info.file_size > INFLATE_FREE and info.file_size > INFLATE_RATIO * max(info.compress_size, 1):
                raise StoreError(
                    f"{path}: {info.filename[:-4]} would inflate from {size_text(info.compress_size)} "
                    f"to {size_text(info.file_size)}; refused (not a file ergodic-sddp wrote)"
                )
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                shape, _, dtype = _array_header(fh, version)
            nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if nbytes > info.file_size:
                raise StoreError(
                    f"{path}: {info.filename[:-4]} declares {size_text(nbytes)} but holds "
                    f"{size_text(info.file_size)}; the file is damaged"
                )
            members[info.filename[:-4]] = (shape, dtype)
            total += nbytes
    check_fits(str(path), memory=total)
    return members


def _array_header(fh, version):
    reader = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in reader:
        raise ValueError(f"unsupported .npy version {version}")
    return reader[version](fh)


RECOMPUTE = "delete it to recompute"  # the advice of a damaged file of a run that recomputes what is missing


def read_npz(path, keys=None) -> dict:
    """All arrays of an ``.npz`` file (or ``keys`` of them), without pickles; sizes are checked
    before inflating (:func:`npz_members`); a damaged file is one line."""
    path = Path(path)
    try:
        npz_members(path)
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in (keys or ()) if k not in d.files]
            if missing:
                raise StoreError(f"{path}: lacks {', '.join(missing)}", RECOMPUTE)
            return {k: d[k] for k in (keys or d.files)}
    except StoreError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise StoreError(f"{path}: empty, truncated or not an .npz file ({reason(exc)})", RECOMPUTE) from None


def reason(exc) -> str:
    text = getattr(exc, "strerror", None) or str(exc)
    return text.splitlines()[0] if text else type(exc).__name__


def digest(data) -> str:
    """A short hash of JSON-able ``data``: floats enter exactly (0.3 and 0.30001 differ)."""
    text = json.dumps(data, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
