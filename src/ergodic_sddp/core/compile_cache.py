"""JAX's persistent compilation cache in the user's cache folder: compile once per machine.

The solver's programs take seconds to compile for each problem shape; with the cache on, a
second process that solves the same shape loads them from disk instead. The command line, the
study and the sweep workers switch it on; the library does not do so by itself in a user's own
program, where one line does::

    import ergodic_sddp as es
    es.enable_compile_cache()

Where: ``$ERGODIC_SDDP_CACHE`` if set (``off`` disables the cache), else
``$XDG_CACHE_HOME/ergodic_sddp``, else ``~/.cache/ergodic_sddp``. A cache problem never fails a
run: an unusable folder gives one warning and every program is compiled as without a cache;
an unreadable or corrupt entry is compiled again (JAX warns and rewrites it).

Beside JAX's entries the command line keeps a note per solver shape it has compiled
(:func:`compiled_before`, :func:`note_compiled`): JAX's own keys hash the traced program, so
only a note says, before JAX is even imported, whether a solve will compile first and for about
how long.
"""

from __future__ import annotations

import json
import os
import tempfile
import warnings
from pathlib import Path

ENV = "ERGODIC_SDDP_CACHE"
MAX_BYTES = 2 << 30  # least recently used entries go beyond this
_enabled: dict = {}  # "folder" -> the folder in use (None: off or unusable), once decided


def cache_folder(environ=None) -> Path | None:
    """The folder the cache would use (None when ``ERGODIC_SDDP_CACHE=off``)."""
    environ = os.environ if environ is None else environ
    value = environ.get(ENV, "").strip()
    if value.lower() == "off":
        return None
    if value:
        return Path(value).expanduser()
    base = environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "ergodic_sddp"


def enable_compile_cache(path=None) -> Path | None:
    """Switch JAX's persistent compilation cache on in ``path`` (default: :func:`cache_folder`).

    Returns the folder in use, or None when the cache is off or the folder cannot be used (one
    warning says why; nothing fails). Calling it again returns the first call's answer. A folder
    set by the user through ``JAX_COMPILATION_CACHE_DIR`` is kept.
    """
    import jax  # here: the command line reads cache_folder and the notes before JAX is imported

    if "folder" in _enabled:
        return _enabled["folder"]
    own = jax.config.jax_compilation_cache_dir
    folder = Path(own) if own else (Path(path).expanduser() if path is not None else cache_folder())
    _enabled["folder"] = folder = usable_folder(folder)
    if folder is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # every program the solver runs, however fast it compiles: a second process compiles nothing
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    if jax.config.jax_compilation_cache_max_size == -1:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    # JAX warns for each entry it cannot read or write, then compiles: say it once per entry text
    warnings.filterwarnings("once", message=r"Error (reading|writing) persistent compilation cache")
    return folder


def usable_folder(folder: Path | None) -> Path | None:
    """``folder`` if it exists or can be made and a file can be written in it, else None (warned)."""
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".probe-"):
            pass
    except OSError as exc:
        warnings.warn(
            f"compilation cache: cannot use {folder} ({exc.strerror or exc}); compiling every "
            f"program in this process (set {ENV}=off or to another folder)",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return folder


NOTES = "shapes"  # the cache's subfolder of notes, one JSON file per solver shape


def _note_path(shape: str) -> Path | None:
    folder = cache_folder()
    return None if folder is None else folder / NOTES / f"{shape}.json"


def compiled_before(shape: str) -> bool:
    """Whether this machine noted compiling solver shape ``shape`` (a hex digest) into the cache."""
    path = _note_path(shape)
    return path is not None and path.is_file()


def typical_compile_seconds() -> float | None:
    """The longest start (compile and first iteration) this machine noted, None before any."""
    folder = cache_folder()
    seconds = []
    for path in (folder / NOTES).glob("*.json") if folder is not None and (folder / NOTES).is_dir() else ():
        try:
            seconds.append(float(json.loads(path.read_text())["start_seconds"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue  # a damaged note is no measurement
    return max(seconds) if seconds else None


def note_compiled(shape: str, start_seconds: float) -> None:
    """Note that shape ``shape`` is compiled, its first start having taken ``start_seconds``; a
    folder that cannot be written is skipped silently (the note only improves a message)."""
    path = _note_path(shape)
    if path is None or path.is_file():
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"start_seconds": round(float(start_seconds), 3)}))
        os.replace(tmp, path)
    except OSError:
        pass
