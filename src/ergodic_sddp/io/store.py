"""Result folders we own: a manifest of what we wrote, a lock, and nothing else touched.

A result folder (the study store of ``reproduce``, the folder of ``solve``, a sweep) carries a
manifest, ``manifest.json``, listing every file ergodic-sddp wrote there. Only those files are
ever removed; a folder that is neither new, empty nor ours is refused. A lock file
(``.lock``, via :mod:`filelock`) keeps a second process out while one works in the folder.
Single files are written atomically by :mod:`ergodic_sddp.core.files`, re-exported here so
that callers of the store need one import.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import socket
from pathlib import Path

from ..core.files import (TMP_SUFFIX, StoreError, atomic_path, atomic_write, copy_file, digest,  # noqa: F401
                          owner_token, read_json, read_npz, write_json, write_npz, write_text)
from ..core.resources import check_fits, size_text  # noqa: F401

MANIFEST = "manifest.json"
LOCK = ".lock"
_STAGING = ".staging-"       # prefix of our staging folders
FORMAT = 2  # 2: the study stores solutions in the Solution file format (every field, history included)


# --- result folders -------------------------------------------------------------------
def owner_alive(name: str) -> bool:
    """Our temporary names end in ``pid@host``; one of this host whose process is gone is stale."""
    stem = name.split(TMP_SUFFIX)[0]
    pid_part, _, host = stem.rpartition("@")
    pid = pid_part.rpartition(".")[2]
    if host != socket.gethostname() or not pid.isdigit():
        return True  # another machine's, or not one of ours: leave it alone
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def folder_kind(path) -> str | None:
    """``"study"``, ``"solve"``, or None for a folder that is not one of ours."""
    manifest = Path(path) / MANIFEST
    m = read_json(manifest) if manifest.is_file() else None
    return m.get("kind") if isinstance(m, dict) else None


def _inside(name) -> bool:
    """A plain relative name below the folder: not absolute, no ``..``, no empty parts."""
    if not isinstance(name, str) or not name:
        return False
    p = Path(name)
    return not p.is_absolute() and ".." not in p.parts and name not in (".", MANIFEST, LOCK)


class Folder:
    """A result folder of one ``kind`` (``"study"`` or ``"solve"``), held under its lock.

    Use as a context manager: ``with Folder.open(path, "study", label="--out") as folder:``.
    ``label`` names the folder in error messages in the user's terms.
    """

    def __init__(self, path: Path, kind: str, label: str):
        self.path, self.kind, self.label = Path(path), kind, label
        self._lock = None
        self._manifest = None

    # -- opening -------------------------------------------------------------------
    @classmethod
    def open(cls, path, kind: str, label: str = "folder", create: bool = True) -> "Folder":
        folder = cls(path, kind, label)
        folder._check(create)
        folder._acquire()
        try:
            folder._load_or_create()
            folder._remove_stale()
        except BaseException:
            folder.close()
            raise
        return folder

    def _check(self, create: bool) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise StoreError(f"{self.label}: {p} is a file, not a folder")
        if not p.exists():
            if not create:
                raise StoreError(f"{self.label}: {p} does not exist")
            p.mkdir(parents=True)
            return
        if (p / MANIFEST).exists():
            return
        if not create:
            raise StoreError(f"{self.label}: {p} is not an ergodic-sddp {self.kind} folder (no {MANIFEST})")
        foreign = [c.name for c in p.iterdir() if c.name != LOCK and TMP_SUFFIX not in c.name]
        if foreign:
            raise StoreError(f"{self.label}: {p} is not empty and is not an ergodic-sddp {self.kind} folder "
                             f"(no {MANIFEST}); nothing there was touched: choose a new or empty folder")

    def _acquire(self) -> None:
        from filelock import FileLock, Timeout
        lock = FileLock(str(self.path / LOCK))
        try:
            lock.acquire(timeout=0)
        except Timeout:
            raise StoreError(f"{self.label}: {self.path} is in use by another ergodic-sddp process; "
                             "wait for it to finish or choose another folder") from None
        self._lock = lock

    def _load_or_create(self) -> None:
        path = self.path / MANIFEST
        if not path.exists():
            self._manifest = {"format": "ergodic-sddp", "version": FORMAT, "kind": self.kind, "complete": True,
                              "files": []}
            self._save()
            return
        m = read_json(path)
        if not isinstance(m, dict) or m.get("format") != "ergodic-sddp" or not isinstance(m.get("files"), list):
            raise StoreError(f"{self.label}: {path} is not an ergodic-sddp manifest; nothing was touched")
        outside = [n for n in m["files"] if not _inside(n)]
        if outside:  # a manifest naming files outside the folder is not ours: never act on it
            raise StoreError(f"{self.label}: {path} names files outside the folder ({outside[0]}); nothing was touched")
        if m.get("kind") != self.kind:
            raise StoreError(f"{self.label}: {self.path} holds a `{m.get('kind')}` result, not a `{self.kind}` one; "
                             "choose another folder")
        if m.get("version") != FORMAT:
            raise StoreError(f"{self.label}: {self.path} was written by another version of ergodic-sddp "
                             f"(store format {m.get('version')}); choose another folder")
        self._manifest = m

    def _remove_stale(self) -> None:
        """Temporary files and staging folders of runs that were killed (never those of a live run)."""
        for p in list(self.path.rglob(f"*{TMP_SUFFIX}*")) + list(self.path.glob(f"{_STAGING}*")):
            if owner_alive(p.name):
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink(missing_ok=True)

    def close(self) -> None:
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the manifest --------------------------------------------------------------
    @property
    def files(self) -> list[str]:
        return list(self._manifest["files"])

    @property
    def complete(self) -> bool:
        return bool(self._manifest.get("complete", True))

    def _save(self) -> None:
        write_json(self.path / MANIFEST, self._manifest)

    def record(self, *names) -> None:
        """Add files, named relative to the folder, to the manifest: they are ours."""
        known = set(self._manifest["files"])
        new = {str(Path(n)) for n in names} - known
        if new:
            self._manifest["files"] = sorted(known | new)
            self._save()

    def adopt(self, *paths) -> None:
        """:meth:`record` for paths inside the folder (as returned by a figure writer)."""
        root = os.path.abspath(self.path)
        self.record(*(os.path.relpath(os.path.abspath(p), root) for p in paths))

    def has(self, name: str) -> bool:
        return name in self._manifest["files"] and (self.path / name).exists()

    def file(self, name: str) -> Path:
        """The path of ``name``, recorded first: a run killed after this leaves nothing unlisted."""
        self.record(name)
        return self.path / name

    # -- writers that record -------------------------------------------------------
    def write_json(self, name: str, data) -> Path:
        write_json(self.file(name), data)
        return self.path / name

    def write_npz(self, name: str, **arrays) -> Path:
        write_npz(self.file(name), **arrays)
        return self.path / name

    def write_with(self, name: str, write) -> Path:
        atomic_write(self.file(name), write)
        return self.path / name

    # -- removing our own files ----------------------------------------------------
    def remove_all(self) -> None:
        """Delete every file of the manifest (links themselves, never what they point to), then
        the folders they leave empty. Nothing unlisted is touched."""
        for name in self._manifest["files"]:
            p = self.path / name
            if p.is_symlink() or p.is_file():
                p.unlink()
        for name in sorted({str(Path(n).parent) for n in self._manifest["files"]}, key=len, reverse=True):
            if name != ".":
                with contextlib.suppress(OSError):  # not empty (a file of the user's): kept
                    (self.path / name).rmdir()
        self._manifest["files"] = []
        self._manifest["complete"] = True
        self._save()

    # -- replacing a whole result set ----------------------------------------------
    @contextlib.contextmanager
    def staging(self):
        """A fresh staging folder inside this one; yields its path. Fill it, then :meth:`switch`.
        If the block fails, the staging folder is removed and the current set stays as it was."""
        stage = self.path / f"{_STAGING}{owner_token()}"
        stage.mkdir()
        try:
            yield stage
        finally:
            if stage.exists():
                shutil.rmtree(stage)

    def switch(self, stage: Path) -> None:
        """Make the files of ``stage`` the folder's result set; files of the old set not in the
        new one are removed. Marked incomplete while the renames run, so a kill in between is
        detected instead of showing a mixed set."""
        new = sorted(str(p.relative_to(stage)) for p in stage.rglob("*") if p.is_file())
        old = self.files
        self._manifest.update(files=sorted(set(old) | set(new)), complete=False)
        self._save()
        for name in new:
            (self.path / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / name, self.path / name)
        for name in set(old) - set(new):
            p = self.path / name
            if p.is_symlink() or p.is_file():
                p.unlink()
        self._manifest.update(files=new, complete=True)
        self._save()

    def require_complete(self) -> None:
        if not self.complete:
            raise StoreError(f"{self.label}: {self.path} holds an incomplete result set (a run was interrupted "
                             "while replacing it); run it again")
