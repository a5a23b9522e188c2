"""Files on disk, in one place: atomic writes, safe reads, and result folders we own.

Every file is written under a temporary name in its own folder and then renamed over the
target (``os.replace``). A reader therefore sees the old file or the new one, never half of
one, a run killed while writing leaves only a temporary file, and a symbolic link at the
target is replaced by the new file instead of being followed (the file it pointed to is not
touched).

A result folder (the study store of ``reproduce``, the folder of ``solve``, a sweep) carries a
manifest, ``manifest.json``, listing every file ergodic-sddp wrote there and every subfolder it
made. Only those files are ever removed; a folder that is neither new, empty nor ours is refused.
A lock file (``.lock``, via :mod:`filelock`) keeps a second process out while one works in the
folder.

Links. Every name the folder reads, writes or removes is checked component by component below
the folder (``lstat``, which does not follow links): a symbolic link where a subfolder is
expected, or a link read as a file, is refused with one line, so nothing outside the folder is
read, written or deleted through one. A link at the very name being written is replaced (the
rename replaces the link itself); a link being removed is unlinked, never what it points to.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import shutil
import socket
import stat
import zipfile
from pathlib import Path

import numpy as np

MANIFEST = "manifest.json"
LOCK = ".lock"
_TMP = ".ergodic-tmp"        # suffix of our temporary files
_STAGING = ".staging-"       # prefix of our staging folders
FORMAT = 1


class StoreError(ValueError):
    """A result folder or file that cannot be used; the message is one line for the user."""


# --- atomic files ---------------------------------------------------------------------
def _owner() -> str:
    """A random token, then who writes: ``token.pid@host`` (parsed by :func:`_owner_alive`)."""
    return f"{secrets.token_hex(4)}.{os.getpid()}@{socket.gethostname()}"


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    For writers that want a file name (matplotlib's animation writer); on an error the
    temporary file is removed and ``path`` is left as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The suffix is kept last: some writers pick the format from it (Pillow for a .gif).
    tmp = path.with_name(f".{path.stem}.{_owner()}{_TMP}{path.suffix}")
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
        raise StoreError(f"{where}: {_reason(exc)}") from None
    if not stat.S_ISREG(mode):
        kind = "a folder" if stat.S_ISDIR(mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(mode) else \
            "not a regular file"
        raise StoreError(f"{where} is {kind}; give a regular file")
    return path


def read_json(path):
    path = regular_file(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise StoreError(f"{path}: unreadable ({_reason(exc)}); delete it or use another folder") from None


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
                raise StoreError(f"{path}: {info.filename[:-4]} would inflate from {size_text(info.compress_size)} "
                                 f"to {size_text(info.file_size)}; refused (not a file ergodic-sddp wrote)")
            with zf.open(info) as fh:
                version = np.lib.format.read_magic(fh)
                shape, _, dtype = _array_header(fh, version)
            nbytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if nbytes > info.file_size:
                raise StoreError(f"{path}: {info.filename[:-4]} declares {size_text(nbytes)} but holds "
                                 f"{size_text(info.file_size)}; the file is damaged")
            members[info.filename[:-4]] = (shape, dtype)
            total += nbytes
    check_fits(str(path), memory=total)
    return members


def _array_header(fh, version):
    reader = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    if version not in reader:
        raise ValueError(f"unsupported .npy version {version}")
    return reader[version](fh)


def read_npz(path, keys=None) -> dict:
    """All arrays of an ``.npz`` file (or ``keys`` of them), without pickles; sizes are checked
    before inflating (:func:`npz_members`); a damaged file is one line."""
    path = Path(path)
    try:
        npz_members(path)
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in (keys or ()) if k not in d.files]
            if missing:
                raise StoreError(f"{path}: lacks {', '.join(missing)}; delete it to recompute")
            return {k: d[k] for k in (keys or d.files)}
    except StoreError:
        raise
    except (OSError, EOFError, ValueError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise StoreError(f"{path}: empty, truncated or not an .npz file ({_reason(exc)}); "
                         "delete it to recompute") from None


def _reason(exc) -> str:
    text = getattr(exc, "strerror", None) or str(exc)
    return text.splitlines()[0] if text else type(exc).__name__


def digest(data) -> str:
    """A short hash of JSON-able ``data``: floats enter exactly (0.3 and 0.30001 differ)."""
    text = json.dumps(data, sort_keys=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# --- what fits on this machine --------------------------------------------------------
def _available_memory() -> int:
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2


def size_text(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return ""


def check_fits(option: str, memory: float, disk: float = 0.0, folder=None) -> None:
    """Refuse, before allocating anything, work whose estimated memory or disk use does not fit."""
    free = _available_memory()
    if memory > free:
        raise ValueError(f"{option}: needs about {size_text(memory)} of memory, more than the "
                         f"{size_text(free)} available; ask for less")
    if disk and folder is not None:
        existing = Path(folder)
        while not existing.exists():
            existing = existing.parent
        room = shutil.disk_usage(existing).free
        if disk > room:
            raise ValueError(f"{option}: needs about {size_text(disk)} of disk, more than the "
                             f"{size_text(room)} free at {existing}; ask for less")


# --- result folders -------------------------------------------------------------------
def _owner_alive(name: str) -> bool:
    """Our temporary names end in ``pid@host``; one of this host whose process is gone is stale."""
    stem = name.split(_TMP)[0]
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
    return StoreError(f"{label}: {path} is a symbolic link; ergodic-sddp never follows links inside its "
                      "folders (they could lead outside it): remove the link or choose another folder")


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
        foreign = [c.name for c in p.iterdir() if c.name != LOCK and _TMP not in c.name]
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
                              "files": [], "folders": []}
            self._save()
            return
        m = read_json(path)
        if not isinstance(m, dict) or m.get("format") != "ergodic-sddp" or not isinstance(m.get("files"), list):
            raise StoreError(f"{self.label}: {path} is not an ergodic-sddp manifest; nothing was touched")
        m.setdefault("folders", [])
        outside = [n for n in m["files"] + list(m["folders"]) if not _inside(n)]
        if outside:  # a manifest naming files outside the folder is not ours: never act on it
            raise StoreError(f"{self.label}: {path} names files outside the folder ({outside[0]}); nothing was touched")
        if m.get("kind") != self.kind:
            raise StoreError(f"{self.label}: {self.path} holds a `{m.get('kind')}` result, not a `{self.kind}` one; "
                             "choose another folder")
        if m.get("version") != FORMAT:
            raise StoreError(f"{self.label}: {self.path} was written by another version of ergodic-sddp "
                             f"(store format {m.get('version')}); choose another folder")
        self._manifest = m
        # refused now, before any work, rather than when the run replaces or removes these files
        self._removable(m["files"])
        for name in m["folders"]:
            checked_path(self.path, name, self.label)

    def _remove_stale(self) -> None:
        """Temporary files and staging folders of runs that were killed (never those of a live run),
        in the folder and in the subfolders it made (never through a link)."""
        found = list(self.path.glob(f"{_STAGING}*")) + [c for c in self.path.iterdir() if _TMP in c.name]
        for sub in set(self.folders) | {str(Path(n).parent) for n in self.files} - {"."}:
            with contextlib.suppress(StoreError):
                where = checked_path(self.path, sub, self.label)
                if where.is_dir():
                    found += [c for c in where.iterdir() if _TMP in c.name]
        for p in found:
            if _owner_alive(p.name):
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

    # -- replacing a whole result set ----------------------------------------------
    @contextlib.contextmanager
    def staging(self):
        """A fresh staging folder inside this one; yields its path. Fill it, then :meth:`switch`.
        If the block fails, the staging folder is removed and the current set stays as it was."""
        stage = self.path / f"{_STAGING}{_owner()}"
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
            raise StoreError(f"{self.label}: {self.path} holds an incomplete result set (a run was interrupted "
                             "while replacing it); run it again")
