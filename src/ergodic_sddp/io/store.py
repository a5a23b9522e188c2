"""Result folders we own: a manifest of what we wrote, a lock, and nothing else touched.

A result folder (the study store of ``reproduce``, the folder of ``solve``, a sweep) carries a
manifest, ``manifest.json``, listing every file ergodic-sddp wrote there and every subfolder it
made. Only those files are ever removed; a folder that is neither new, empty nor ours is refused.
A lock (:class:`FolderLock`, an exclusive ``flock`` on ``.lock``) keeps a second process out
while one works in the folder; the lock file is removed when the lock is released. Single files are written atomically by :mod:`ergodic_sddp.core.files`, re-exported here
so that callers of the store need one import.

Links. Every name the folder reads, writes or removes is checked component by component below
the folder (``lstat``, which does not follow links): a symbolic link where a subfolder is
expected, or a link read as a file, is refused with one line, so nothing outside the folder is
read, written or deleted through one. A link at the very name being written is replaced (the
rename replaces the link itself); a link being removed is unlinked, never what it points to.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import socket
import stat
from pathlib import Path

from ..core.files import (
    RECOMPUTE,  # noqa: F401  (re-exported)
    TMP_SUFFIX,
    StoreError,
    atomic_path,  # noqa: F401  (re-exported)
    atomic_write,
    copy_file,  # noqa: F401  (re-exported)
    digest,  # noqa: F401  (re-exported)
    npz_members,  # noqa: F401  (re-exported)
    owner_token,
    read_json,
    read_npz,  # noqa: F401  (re-exported)
    regular_file,  # noqa: F401  (re-exported)
    write_json,
    write_npz,
    write_text,  # noqa: F401  (re-exported)
)
from ..core.cleanup import forget, register, removed_on_abort
from ..core.resources import check_fits, size_text  # noqa: F401

try:
    import fcntl
except ImportError:  # not POSIX: FolderLock falls back to filelock's lock
    fcntl = None

MANIFEST = "manifest.json"
LOCK = ".lock"
_STAGING = ".staging-"  # prefix of our staging folders
FORMAT = 2  # 2: the study stores solutions in the Solution file format (every field, history included)


@contextlib.contextmanager
def advising(advice: str):
    """Inside the block, a :class:`StoreError` that gives advice gives ``advice`` instead: what the
    user can do from where the caller stands (``plot`` cannot recompute a damaged file)."""
    try:
        yield
    except StoreError as exc:
        raise exc.advised(advice) from None


# --- the lock -------------------------------------------------------------------------
class FolderLock:
    """An exclusive lock on the file ``path``, taken without waiting; its file is removed on release.

    Removing a lock file is safe here because every taker checks, once it holds the lock, that
    ``path`` still names the file it locked. A process that opened the file before the holder
    removed it, and locks it after, finds the name gone (or naming a newer file) and tries again
    with the file there now; the holder removes the name while it still holds the lock, so no one
    can take the removed file's lock while the name still leads to it. The lock is ``flock``'s,
    the one :mod:`filelock` takes on POSIX systems, so a process holding filelock's lock on the
    same file keeps this one out too. Without ``flock`` (Windows, a file system that lacks it) it
    is filelock's own lock, and its file stays: the folder's ``.gitignore`` covers it."""

    def __init__(self, path):
        self.path = Path(path)
        self._fd = None
        self._other = None  # filelock's lock, where flock is missing
        self._abort: int | None = None  # its number in core.cleanup while held

    def acquire(self) -> bool:
        """Take the lock: True, or False when another process holds it."""
        while fcntl is not None:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                os.close(fd)
                if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
                    return False
                if exc.errno not in (errno.ENOSYS, errno.ENOLCK, errno.EOPNOTSUPP):
                    raise
                break  # no flock on this file system
            if self._names(fd):
                self._fd = fd
                self._abort = register(self._remove_file)
                return True
            os.close(fd)  # its holder removed this file after we opened it: lock the one there now
        return self._acquire_other()

    def _acquire_other(self) -> bool:
        from filelock import FileLock, Timeout

        lock = FileLock(str(self.path))
        try:
            lock.acquire(timeout=0)
        except Timeout:
            return False
        self._other = lock
        return True

    def _names(self, fd: int) -> bool:
        """Whether ``path`` names the file open as ``fd`` (not removed, not replaced)."""
        try:
            now = os.lstat(self.path)
        except FileNotFoundError:
            return False
        held = os.fstat(fd)
        return (now.st_dev, now.st_ino) == (held.st_dev, held.st_ino)

    def _remove_file(self) -> None:
        """Remove the lock file while still holding the lock: what a process ended from another
        thread does (core.cleanup); the lock itself ends with the process."""
        fd = self._fd
        if fd is not None and self._names(fd):
            os.unlink(self.path)

    def release(self) -> None:
        """Remove the lock file, then unlock (in that order: see the class)."""
        if self._abort is not None:
            forget(self._abort)
            self._abort = None
        if self._fd is not None:
            if self._names(self._fd):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
            os.close(self._fd)  # closing the only descriptor unlocks
            self._fd = None
        if self._other is not None:
            self._other.release()
            self._other = None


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
    m = _read_manifest(manifest) if manifest.is_file() else None
    return m.get("kind") if isinstance(m, dict) else None


# The manifest is how a folder knows its files: deleting a damaged one leaves a folder no run takes.
LOST_MANIFEST = (
    "the folder's record of its files is lost: delete the whole folder (after saving what you need) or use another"
)


def _read_manifest(path: Path):
    with advising(LOST_MANIFEST):
        return read_json(path)


def _relative(name) -> bool:
    """A plain relative name below a folder: not absolute, no ``..``, no empty name."""
    if not isinstance(name, str) or not name or "\0" in name:
        return False
    p = Path(name)
    return not p.is_absolute() and ".." not in p.parts and name != "."


def _inside(name) -> bool:
    """A name a manifest may list: :func:`_relative`, and not the manifest or the lock."""
    return _relative(name) and name not in (MANIFEST, LOCK)


def _link_refused(label: str, path: Path) -> StoreError:
    return StoreError(
        f"{label}: {path} is a symbolic link; ergodic-sddp never follows links inside its "
        "folders (they could lead outside it): remove the link or choose another folder"
    )


def checked_path(root, name: str, label: str = "folder", final_link_ok: bool = False) -> Path:
    """``root / name`` after checking each component below ``root`` without following links.

    Refused (:class:`StoreError`, one line): a link anywhere on the way, a file where a folder
    is expected, and a link at the name itself unless ``final_link_ok`` (a writer replaces it,
    a remover unlinks it). Components that do not exist yet are fine: they are created later
    as real folders (:meth:`Folder.file`). A name leaving ``root`` (absolute, ``..``) is refused."""
    if not _relative(name):
        raise StoreError(f"{label}: {name!r} is not a name inside {root}; nothing was read or written")
    parts = Path(name).parts
    path = Path(root)
    for i, part in enumerate(parts):
        path = path / part
        try:
            mode = os.lstat(path).st_mode
        except FileNotFoundError:
            break
        last = i == len(parts) - 1
        if stat.S_ISLNK(mode) and not (last and final_link_ok):
            raise _link_refused(label, path)
        if not last and not stat.S_ISDIR(mode):
            raise StoreError(f"{label}: {path} is not a folder; remove it or choose another folder")
    return Path(root) / name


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
        if (p / MANIFEST).is_symlink():
            raise _link_refused(self.label, p / MANIFEST)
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
            raise StoreError(
                f"{self.label}: {p} is not empty and is not an ergodic-sddp {self.kind} folder "
                f"(no {MANIFEST}); nothing there was touched: choose a new or empty folder"
            )

    def _acquire(self) -> None:
        lock = FolderLock(self.path / LOCK)
        try:
            held = lock.acquire()
        except OSError as exc:
            if exc.errno == errno.ELOOP:  # O_NOFOLLOW met a link at .lock
                raise _link_refused(self.label, self.path / LOCK) from None
            raise
        if not held:
            raise StoreError(
                f"{self.label}: {self.path} is in use by another ergodic-sddp process; "
                "wait for it to finish or choose another folder"
            )
        self._lock = lock

    def _load_or_create(self) -> None:
        path = self.path / MANIFEST
        if not path.exists():
            self._manifest = {
                "format": "ergodic-sddp",
                "version": FORMAT,
                "kind": self.kind,
                "complete": True,
                "files": [],
                "folders": [],
            }
            self._save()
            return
        m = _read_manifest(path)
        if not isinstance(m, dict) or m.get("format") != "ergodic-sddp" or not isinstance(m.get("files"), list):
            raise StoreError(f"{self.label}: {path} is not an ergodic-sddp manifest; nothing was touched")
        m.setdefault("folders", [])
        outside = [n for n in m["files"] + list(m["folders"]) if not _inside(n)]
        if outside:  # a manifest naming files outside the folder is not ours: never act on it
            raise StoreError(f"{self.label}: {path} names files outside the folder ({outside[0]}); nothing was touched")
        if m.get("kind") != self.kind:
            raise StoreError(
                f"{self.label}: {self.path} holds a `{m.get('kind')}` result, not a `{self.kind}` one; "
                "choose another folder"
            )
        if m.get("version") != FORMAT:
            raise StoreError(
                f"{self.label}: {self.path} was written by another version of ergodic-sddp "
                f"(store format {m.get('version')}); choose another folder"
            )
        self._manifest = m
        # refused now, before any work, rather than when the run replaces or removes these files
        self._removable(m["files"])
        for name in m["folders"]:
            checked_path(self.path, name, self.label)

    def _remove_stale(self) -> None:
        """Temporary files and staging folders of runs that were killed (never those of a live run),
        in the folder and in the subfolders it made (never through a link)."""
        found = list(self.path.glob(f"{_STAGING}*")) + [c for c in self.path.iterdir() if TMP_SUFFIX in c.name]
        for sub in set(self.folders) | {str(Path(n).parent) for n in self.files} - {"."}:
            with contextlib.suppress(StoreError):
                where = checked_path(self.path, sub, self.label)
                if where.is_dir():
                    found += [c for c in where.iterdir() if TMP_SUFFIX in c.name]
        for p in found:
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
    def folders(self) -> list[str]:
        """The subfolders this folder's runs made (real folders, never links)."""
        return list(self._manifest.get("folders", []))

    @property
    def complete(self) -> bool:
        return bool(self._manifest.get("complete", True))

    def _save(self) -> None:
        write_json(self.path / MANIFEST, self._manifest)

    def mark_incomplete(self) -> None:
        """The folder holds no whole result set until the next :meth:`switch` (its first run is under
        way, or was interrupted): :meth:`require_complete` refuses it, and the manifest says so."""
        if self.complete:
            self._manifest["complete"] = False
            self._save()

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
        """Whether ``name`` is ours and there; a link on its way is refused (:func:`checked_path`)."""
        return name in self._manifest["files"] and self.path_of(name).exists()

    def path_of(self, name: str) -> Path:
        """The path of ``name`` for reading: refused if it, or a folder on its way, is a link."""
        return checked_path(self.path, name, self.label)

    def subfolder(self, name: str) -> Path:
        """The subfolder ``name``, made here as a real folder and recorded in the manifest; a link or
        a file in its place is refused."""
        if not _inside(name):
            raise StoreError(f"{self.label}: {name!r} is not a name inside the folder")
        path = checked_path(self.path, name, self.label)
        parent = str(Path(name).parent)
        if parent != ".":
            self.subfolder(parent)
        if path.exists() and not path.is_dir():
            raise StoreError(f"{self.label}: {path} is not a folder; remove it or choose another folder")
        if name not in self._manifest["folders"]:
            self._manifest["folders"] = sorted(set(self._manifest["folders"]) | {name})
            self._save()
        with contextlib.suppress(FileExistsError):
            path.mkdir()
        return path

    def _target(self, name: str) -> Path:
        """The checked path of ``name`` for writing, its folders made (:meth:`subfolder`)."""
        if not _inside(name):
            raise StoreError(f"{self.label}: {name!r} is not a name inside the folder")
        parent = str(Path(name).parent)
        if parent != ".":
            self.subfolder(parent)
        return checked_path(self.path, name, self.label, final_link_ok=True)

    def file(self, name: str) -> Path:
        """The path of ``name`` for writing, recorded first (a run killed after this leaves nothing
        unlisted); its folders are real subfolders of this one (:meth:`subfolder`)."""
        path = self._target(name)
        self.record(name)
        return path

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
    def _removable(self, names) -> list[Path]:
        """The paths of ``names`` to remove, every one checked before any is removed: a link on
        the way refuses the whole removal (nothing is touched)."""
        return [checked_path(self.path, n, self.label, final_link_ok=True) for n in names]

    @staticmethod
    def _unlink(paths) -> None:
        for p in paths:
            if p.is_symlink() or p.is_file():
                p.unlink()

    def remove_all(self) -> None:
        """Delete every file of the manifest (links themselves, never what they point to), then
        the folders it made that are left empty. Nothing unlisted is touched."""
        self._unlink(self._removable(self._manifest["files"]))
        made = set(self.folders) | {str(Path(n).parent) for n in self._manifest["files"]} - {"."}
        for name in sorted(made, key=len, reverse=True):
            p = self.path / name
            if p.is_dir() and not p.is_symlink():
                with contextlib.suppress(OSError):  # not empty (a file of the user's): kept
                    p.rmdir()
        self._manifest["files"] = []
        self._manifest["folders"] = []
        self._manifest["complete"] = True
        self._save()

    def remove_under(self, name: str) -> None:
        """Delete the files of the manifest inside the subfolder ``name`` (links themselves, never
        what they point to), then the folders this folder made there that are left empty. Nothing
        unlisted is touched; the rest of the manifest stays as it is."""
        prefix = f"{name}/"
        inside = [n for n in self._manifest["files"] if n.startswith(prefix)]
        self._unlink(self._removable(inside))
        made = [f for f in self.folders if f == name or f.startswith(prefix)]
        kept = []
        for f in sorted(made, key=len, reverse=True):
            p = checked_path(self.path, f, self.label, final_link_ok=True)
            if p.is_dir() and not p.is_symlink():
                try:
                    p.rmdir()
                except OSError:  # not empty (a file of the user's): kept
                    kept.append(f)
        self._manifest["files"] = [n for n in self._manifest["files"] if not n.startswith(prefix)]
        self._manifest["folders"] = sorted(set(self.folders) - set(made) | set(kept))
        self._save()

    # -- replacing a whole result set ----------------------------------------------
    @contextlib.contextmanager
    def staging(self):
        """A fresh staging folder inside this one; yields its path. Fill it, then :meth:`switch`.
        If the block fails, the staging folder is removed and the current set stays as it was."""
        stage = self.path / f"{_STAGING}{owner_token()}"
        with removed_on_abort(stage):  # also by a process ended before this block's end (core.cleanup)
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
        gone = self._removable(sorted(set(old) - set(new)))
        targets = [self._target(name) for name in new]  # checked, their folders made
        self._manifest.update(files=sorted(set(old) | set(new)), complete=False)
        self._save()
        for name, target in zip(new, targets):
            os.replace(stage / name, target)
        self._unlink(gone)
        self._manifest.update(files=new, complete=True)
        self._save()

    def require_complete(self) -> None:
        if not self.complete:
            raise StoreError(
                f"{self.label}: {self.path} holds an incomplete result set (a run was interrupted "
                "while replacing it); run it again"
            )
