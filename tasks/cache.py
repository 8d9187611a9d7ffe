"""What makes a cached stage folder a promise: ids that follow contents, and folders that appear whole.

A stage's id (`config_digest`) hashes everything that can change its result:
- its parameters and its settings dataclasses in full (`Stage.config_params`);
- the ids of the stages it reads (so a change upstream reruns everything downstream);
- the digests of the dataset files it reads (`tree_digest`: names and bytes of every file);
- its code version (`code_version`: the source of its module and of every project module that
  module imports, transitively) and the versions of the libraries that compute results.

File digests are cached per output root, keyed by path, size, mtime, ctime and inode, so a rerun
over hundreds of photos reads none of them again; a file rewritten in any way gets a new ctime.

A stage folder is built under a hidden name unique to the process (`build_folder`), while the
process holds an exclusive lock on that stage's lock file, and renamed into place when whole. A
second process that wants the same folder waits on the lock and then finds the folder done; any
temporary folder found while holding the lock belongs to a process that died (the lock dies with
its holder), so it is swept away.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import importlib.metadata
import json
import logging
import os
import re
import secrets
import shutil
import socket
import sys
from functools import lru_cache
from pathlib import Path

from data.io import MachineFault

log = logging.getLogger("semantic_photogrammetry")

REPO_ROOT = Path(__file__).resolve().parents[1]
# Libraries whose version can change a stage's numbers.
# The libraries whose versions are in every stage's id; a stage adds those only it uses (`Stage.libraries`).
RESULT_LIBRARIES = ("numpy", "opencv-python-headless", "pycolmap", "open3d", "onnxruntime", "pyarrow")
ID_LENGTH = 12
_CHUNK = 1 << 20


def config_digest(config: dict) -> str:
    """The short id of a JSON-able configuration (key order does not matter)."""
    blob = json.dumps(config, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:ID_LENGTH]


# ------------------------------------------------------------------------------ file contents
_memory: dict[tuple, str] = {}


def _stat_key(path: Path) -> tuple:
    st = path.stat()
    return str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino


def read_sha256(path: os.PathLike) -> str:
    """sha256 of a file's bytes, read now (no memory of an earlier read)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def file_digest(path: os.PathLike, cache_dir: Path | None = None) -> str:
    """sha256 of a file's bytes, remembered in memory and (when given) in cache_dir."""
    path = Path(path)
    key = _stat_key(path)
    if key in _memory:
        return _memory[key]
    entry = None
    if cache_dir is not None:
        entry = Path(cache_dir) / hashlib.sha1(key[0].encode()).hexdigest()
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError):  # a damaged entry is a miss
            stored = json.loads(entry.read_text())
            if tuple(stored["key"]) == key:
                _memory[key] = stored["digest"]
                return stored["digest"]
    digest = _memory[key] = read_sha256(path)
    if entry is not None:
        with contextlib.suppress(OSError):  # the cache only saves time: a read-only output is fine
            entry.parent.mkdir(parents=True, exist_ok=True)
            tmp = entry.with_name(f".{entry.name}.{os.getpid()}-{secrets.token_hex(4)}")
            tmp.write_text(json.dumps({"key": key, "digest": digest}))
            os.replace(tmp, entry)
    return digest


def _files_below(folder: Path) -> list[Path]:
    """Every file under folder, following symbolic links to folders (each real folder once)."""
    files, seen = [], set()
    for root, dirs, names in os.walk(folder, followlinks=True):
        real = os.path.realpath(root)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        files += [Path(root) / name for name in names]
    return sorted(f for f in files if f.is_file())


def tree_digest(path: os.PathLike, cache_dir: Path | None = None) -> str | None:
    """Digest of a file, or of a folder's relative file names and contents (recursively, through
    symbolic links); None when nothing is there. Unreadable files count by their name, so that a
    check can name them."""
    path = Path(path)
    if path.is_file():
        return file_digest(path, cache_dir)
    if not path.is_dir():
        return None
    return files_digest(path, _files_below(path), cache_dir)


def files_digest(root: Path, files, cache_dir: Path | None = None) -> str:
    """Digest of some files' names (relative to root) and contents, or of folders' (`tree_digest`)."""
    h = hashlib.sha256()
    for file in sorted(Path(f) for f in files):
        try:
            digest = tree_digest(file, cache_dir) if file.is_dir() else file_digest(file, cache_dir)
        except OSError as err:
            digest = f"unreadable: {err.strerror}"
        h.update(f"{file.relative_to(root).as_posix()}\0{digest}\n".encode())
    return h.hexdigest()


# ------------------------------------------------------------------------------ code versions
def _module_file(name: str) -> Path | None:
    """The source file of a project module by its dotted name (nothing is imported), or of a
    module already loaded from elsewhere (a stage defined outside the project); else None."""
    base = REPO_ROOT.joinpath(*name.split("."))
    for path in (base / "__init__.py", base.with_suffix(".py")):  # Python's order: a package first
        if path.is_file():
            return path
    origin = getattr(sys.modules.get(name), "__file__", None)
    return Path(origin) if origin and origin.endswith(".py") else None


_IMPORT_LINE = re.compile(r"^\s*(?:from\s+([A-Za-z_][\w.]*)\s+import\s+(.*)|import\s+([A-Za-z_].*))$")


def _project_imports(source: str) -> set[str]:
    """Project modules that a module's source imports (anywhere in it, lazy imports included).

    Read line by line, not parsed (parsing and walking the project's sources took 1.3 s of every
    fresh process's first check): an import statement's line, and for `from X import (...)` the
    lines up to its closing parenthesis. A line in a docstring that reads like an import adds a
    module that is not imported, which only makes ids depend on more code, never on less."""
    found = set()
    lines = [line.split("#", 1)[0] for line in source.splitlines()]
    k = 0
    while k < len(lines):
        match = _IMPORT_LINE.match(lines[k])
        k += 1
        if not match:
            continue
        if match.group(1) is None:
            found.update(part.split()[0] for part in match.group(3).split(",") if part.split())
            continue
        module, names = match.group(1), match.group(2)
        while ("(" in names and ")" not in names or names.rstrip().endswith("\\")) and k < len(lines):
            names = names.rstrip().rstrip("\\") + " " + lines[k]
            k += 1
        found.add(module)
        found.update(f"{module}.{part.split()[0]}" for part in names.replace("(", " ").replace(")", " ").split(",")
                     if part.split())
    return {name for name in found if (REPO_ROOT / name.split(".")[0] / "__init__.py").is_file()
            and _module_file(name)}


@lru_cache(maxsize=None)
def _imports_of(name: str) -> frozenset[str]:
    """`_project_imports` of a project module, parsed once per process as `code_version` is taken
    once: the stages share most of their imports (13 stage modules took 1.5-3 s parsing each
    other's sources again)."""
    return frozenset(_project_imports(_module_file(name).read_text()))


@lru_cache(maxsize=None)
def code_version(module: str) -> str:
    """Digest of a module's source and of every project module it imports, transitively."""
    seen, todo, h = set(), [module], hashlib.sha256()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo.extend(_imports_of(name) - seen)
    for name in sorted(seen):
        h.update(f"{name}\0{_module_file(name).read_text()}\0".encode())
    return h.hexdigest()[:ID_LENGTH]


@lru_cache(maxsize=None)
def library_versions(names: tuple[str, ...] = RESULT_LIBRARIES) -> dict[str, str | None]:
    versions = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


# ------------------------------------------------------------------------------ whole folders
FAULT_ERRNOS = {errno.ENOSPC: "cannot write {}: the disk is full: free space there or pass --output on another disk",
                errno.EDQUOT: "cannot write {}: the disk quota is exceeded: free space or pass --output elsewhere",
                errno.EROFS: "cannot write {}: the file system is read-only: pass --output PATH of a writable folder",
                errno.EACCES: "permission denied on {}: give this user access to it (for the output, or pass "
                              "--output PATH of a writable folder)",
                errno.EPERM: "permission denied on {}: give this user access to it (for the output, or pass "
                             "--output PATH of a writable folder)"}


def machine_fault(err: BaseException, where: Path) -> MachineFault | None:
    """The one-line MachineFault for a full disk or a file this user may not read or write, else
    None. COLMAP's SQLite reports a full disk in its message, not its errno."""
    if isinstance(err, OSError) and err.errno in FAULT_ERRNOS:
        return MachineFault(FAULT_ERRNOS[err.errno].format(err.filename or where))
    text = str(err).lower()
    if "disk is full" in text or "no space left" in text:
        return MachineFault(FAULT_ERRNOS[errno.ENOSPC].format(where))
    if "readonly database" in text or "read-only file system" in text:
        return MachineFault(FAULT_ERRNOS[errno.EROFS].format(where))
    return None


@contextlib.contextmanager
def writing_into(where: Path):
    """Turn a full disk or an unwritable output inside the block into one MachineFault."""
    try:
        yield
    except MachineFault:
        raise
    except Exception as err:
        fault = machine_fault(err, where)
        if fault is None:
            raise
        raise fault from err


def _temporary_prefix(target: Path) -> str:
    return f".{target.name}.tmp-"


@contextlib.contextmanager
def build_folder(target: Path, is_complete, what: str = ""):
    """Yield a fresh temporary folder to fill for `target` and rename it into place when the
    block ends; yield None when another process completed target while this one waited.
    `is_complete(path)` says whether a folder is whole."""
    target = Path(target)
    locks = target.parent / ".locks"
    with writing_into(target.parent):
        locks.mkdir(parents=True, exist_ok=True)
        lock = open(locks / f"{target.name}.lock", "a+")
    with lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s: another process is building %s; waiting for it to finish", what or "build", target)
            fcntl.flock(lock, fcntl.LOCK_EX)
        if is_complete(target):
            yield None
            return
        for abandoned in target.parent.glob(_temporary_prefix(target) + "*"):
            log.info("%s: removing %s, left by a process that was stopped", what or "build", abandoned)
            shutil.rmtree(abandoned, ignore_errors=True)
        tmp = target.parent / f"{_temporary_prefix(target)}{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(4)}"
        with writing_into(tmp):
            tmp.mkdir()
            try:
                yield tmp
                if target.exists():  # an incomplete folder of an older version: replace it
                    stale = target.parent / f"{_temporary_prefix(target)}stale-{secrets.token_hex(4)}"
                    os.rename(target, stale)
                    shutil.rmtree(stale, ignore_errors=True)
                os.rename(tmp, target)
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
