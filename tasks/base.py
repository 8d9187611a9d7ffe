"""What every stage task shares: configuration ids that follow contents, whole output folders.

A stage's output is one folder, `OUTPUT/<dataset name>/<stage>-<config id>/`, built under a
hidden temporary name unique to the process and renamed when whole (`tasks.cache.build_folder`);
it counts as done only when it holds `stage.json`, written last. The config id hashes the task's
parameters, its settings dataclass in full, the ids of the stages it requires, the digests of the
dataset files it reads, and its code version (`tasks.cache`): any change to what could change a
result reruns exactly the stages downstream of it, and nothing else. Stage classes inherit the
parameters of the stages they require (`luigi.util.inherits`) so that `clone()` can build those.
"""
from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import logging
import os
import resource
import socket
import threading
import time
from pathlib import Path

import luigi

from data.dataset import Dataset
from data.io import USER_FACING_ERRORS, InputError, read_json, write_json
from tasks.cache import (RESULT_LIBRARIES, build_folder, code_version, config_digest, files_digest, library_versions,
                         read_sha256, writing_into)
from tasks.params import output_folder, shared_parameter
from tasks.progress import Progress, terminal

log = logging.getLogger("semantic_photogrammetry")

# Parameters that locate results but do not change them (the dataset counts by its contents).
UNHASHED_PARAMS = frozenset({"output_root", "dataset"})
STAGE_RECORD = "stage.json"
CLAIM_FILE = "dataset.json"
FAILURE_FILE = "failure.json"   # beside a dataset's results: the last failure, for the nightly batch


def record_failure(run_dir: Path, stage: str, exception: BaseException, dataset_root: Path | None = None) -> str | None:
    """failure.json beside the dataset's results, which the nightly batch reports (not in a
    folder that belongs to another dataset, not for a dataset folder that does not exist, which
    has no results folder to make, and never a second error when the disk is full).
    Returns Luigi's explanation for a user's mistake or a fault of the machine (its message
    alone), None for anything else (a bug: Luigi keeps the traceback)."""
    message = f"{stage}: {exception}"
    missing_dataset = dataset_root is not None and not Path(dataset_root).is_dir()
    if not isinstance(exception, RunDirTaken) and not missing_dataset:
        try:
            write_json(Path(run_dir) / FAILURE_FILE, {"stage": stage, "error": message})
        except OSError as err:
            log.error("%s: could not record the failure in %s (%s)", stage, run_dir, err.strerror)
    return message if isinstance(exception, USER_FACING_ERRORS) else None


def folder_files(folder: Path) -> dict[str, list]:
    """Every file a stage wrote into its folder but its record: relative path -> [bytes, sha256]
    (the folder was just written: its files are read back from the page cache)."""
    files = {}
    for root, _, names in os.walk(folder):
        for name in names:
            path = Path(root) / name
            relative = path.relative_to(folder).as_posix()
            if relative != STAGE_RECORD:
                files[relative] = [path.stat().st_size, read_sha256(path)]
    return dict(sorted(files.items()))


def _read_record(folder: Path) -> dict | None:
    try:
        record = read_json(Path(folder) / STAGE_RECORD)
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def folder_damage(folder: Path, verify: bool = False, record: dict | None = None) -> list[str]:
    """What is wrong with a stage folder ([] when whole): its stage.json (written last, inside
    the rename) missing or unreadable, or a file it lists missing or of another size; with
    `verify`, also a file whose bytes no longer give the digest recorded. Without `verify` it only
    reads the record (or takes the one given, as read already) and stats the files
    (milliseconds), so every run can afford it."""
    record = _read_record(folder) if record is None else record
    if record is None:
        return [f"{STAGE_RECORD} is missing or unreadable"]
    files = record.get("files")
    if not isinstance(files, dict):
        return [f"{STAGE_RECORD} lists no files (a folder of an older version)"]
    damage = []
    for relative, (size, digest) in files.items():
        path = Path(folder) / relative
        try:
            actual = path.stat().st_size
        except OSError:
            damage.append(f"{relative} is missing")
            continue
        if actual != size:
            damage.append(f"{relative} is {actual} bytes, not {size}")
        elif verify and read_sha256(path) != digest:
            damage.append(f"{relative} has other contents than were written")
    return damage


def is_stage_folder(path: Path) -> bool:
    """A stage folder is whole when its stage.json is there and every file it lists is there at
    its size (folder_damage)."""
    return not folder_damage(path)


def record_digest(folder: Path) -> str | None:
    """What identifies one build of a stage folder (its stage.json's bytes: parameters, files,
    digests and build time), or None where there is none."""
    try:
        return hashlib.sha256((Path(folder) / STAGE_RECORD).read_bytes()).hexdigest()[:16]
    except OSError:
        return None


_checks = threading.local()   # one complete() sweep's answers and ids per task (see `completeness_sweep`)


@contextlib.contextmanager
def completeness_sweep():
    """One check of a chain (the outermost call opens it, the calls it makes join it): each task's
    completeness and config id are computed once in it. A chain of 96 views asks for Ingest's id
    through every block's inputs; without the sweep that is the 96 photos' digests (stat-cached,
    still a resolve and a stat each) hundreds of times."""
    if getattr(_checks, "answers", None) is not None:
        yield
        return
    _checks.answers, _checks.ids = {}, {}
    try:
        yield
    finally:
        _checks.answers = _checks.ids = None
_damage_told: set[tuple[str, tuple[str, ...]]] = set()
_verified: set[tuple[str, str | None]] = set()   # folders whose digests this process has re-read


def tell_damage(stage: str, folder: Path, damage: list[str]) -> None:
    """Log once per process what is wrong with a stage folder that will be rebuilt."""
    key = (str(folder), tuple(damage))
    if key not in _damage_told:
        _damage_told.add(key)
        shown = "; ".join(damage[:3]) + (f"; and {len(damage) - 3} more" if len(damage) > 3 else "")
        log.warning("%s: %s is damaged (%s): it is rebuilt, and every stage after it", stage, folder, shown)


class StageTarget(luigi.LocalTarget):
    """A stage folder: it exists for Luigi only when whole."""

    def exists(self) -> bool:
        return is_stage_folder(Path(self.path))


def run_dir_owner(run_dir: Path) -> Path | None:
    """The dataset whose results OUTPUT/<dataset name>/ holds, or None before its first run."""
    claim = Path(run_dir) / CLAIM_FILE
    try:
        return Path(read_json(claim)["dataset"])
    except (OSError, ValueError, KeyError):
        return None


class RunDirTaken(InputError):
    """OUTPUT/<dataset name>/ belongs to another dataset of the same folder name."""


RUN_LOCK = ".locks/run.lock"   # held shared by every process that runs stages of the dataset
_run_locks: dict[str, object] = {}


def hold_run_lock(run_dir: Path) -> None:
    """Hold OUTPUT/<dataset>/.locks/run.lock shared until this process ends, so that Prune
    (which needs it exclusive) never removes what a run in progress may still read."""
    key = str(Path(run_dir).resolve())
    if key in _run_locks:
        return
    path = Path(run_dir) / RUN_LOCK
    with writing_into(path.parent):
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path, "a+")
    fcntl.flock(lock, fcntl.LOCK_SH)
    _run_locks[key] = lock


def claim_run_dir(run_dir: Path, dataset_root: Path) -> None:
    """Make OUTPUT/<dataset name>/ this dataset's: record its absolute path there on first use
    (under a lock, so two datasets of one name cannot both take it), and refuse another dataset
    of the same folder name while the first one still exists. The process holds the dataset's
    run lock from then on (hold_run_lock)."""
    if run_dir_owner(run_dir) != dataset_root:
        with writing_into(run_dir):
            Path(run_dir).mkdir(parents=True, exist_ok=True)
            with open(Path(run_dir) / f".{CLAIM_FILE}.lock", "a+") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                owner = run_dir_owner(run_dir)
                if owner != dataset_root:
                    if owner is not None and owner.is_dir():
                        raise RunDirTaken(f"{run_dir} holds the results of dataset {owner}, and {dataset_root} has "
                                          f"the same folder name: pass another --output for {dataset_root}, or "
                                          "rename one of the folders")
                    if owner is not None:
                        log.info("dataset %s has moved to %s: %s is now its results folder", owner, dataset_root,
                                 run_dir)
                    write_json(Path(run_dir) / CLAIM_FILE, {"dataset": str(dataset_root)})
    hold_run_lock(run_dir)


class Stage(luigi.Task):
    """A pipeline stage over one dataset; subclasses set `stage` and implement `build(out_dir)`."""

    stage: str = ""
    # report key -> path inside the stage's folder, for report.json's artefacts
    publishes: dict[str, str] = {}
    # parameters the stages it requires also take, that this stage reads itself all the same
    # (tests/test_cache.py finds every `self.<parameter>` a stage reads in its source)
    reads_upstream_params: tuple[str, ...] = ()
    # the libraries whose versions can change its result (the cache's core set, and its own)
    libraries: tuple[str, ...] = RESULT_LIBRARIES

    dataset = shared_parameter(luigi.Parameter, "dataset",
                               description="dataset folder; empty: the built-in synthetic scene")
    output_root = shared_parameter(luigi.Parameter, "output", check=output_folder,
                                   description="folder that receives OUTPUT/<dataset name>/...")
    verify = luigi.BoolParameter(default=False, significant=False,
                                 description="re-read every file of every stage in the chain against "
                                             "the digests in its stage.json (without it: presence and sizes)")

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.scene_task()  # a bad --BuiltinScene-* value stops the run here, in one line

    def scene_task(self):
        """The built-in scene's task when no dataset is given (the one place that decides it)."""
        if self.dataset:
            return None
        from tasks.builtin_scene import BuiltinScene
        return BuiltinScene(output_root=self.output_root)

    def dataset_root(self) -> Path:
        scene = self.scene_task()
        return scene.dataset_root() if scene else Path(self.dataset).expanduser().resolve()

    def dataset_reader(self) -> Dataset:
        return Dataset(self.dataset_root())

    def run_dir(self) -> Path:
        return Path(self.output_root) / self.dataset_root().name

    def dataset_inputs(self) -> list[Path]:
        """The dataset files and folders this stage reads; their names and contents are in its id."""
        return []

    def digest_cache(self) -> Path:
        return Path(self.output_root) / ".cache" / "digests"

    def settings(self):
        """The settings dataclass this stage computes with, or None; hashed in full into the id."""
        return None

    def hashed_param_names(self) -> set[str]:
        """Its own parameters (those no required stage takes: the others reach its id through
        that stage's id, as gokart does), and the upstream ones it reads itself."""
        upstream = {name for task in luigi.task.flatten(self.requires()) for name, _ in task.get_params()}
        own = {name for name, _ in self.get_params() if name not in upstream}
        return (own | set(self.reads_upstream_params)) - UNHASHED_PARAMS

    def config_params(self) -> dict:
        hashed = self.hashed_param_names()
        params = {k: v for k, v in self.to_str_params(only_significant=True).items() if k in hashed}
        params["requires"] = sorted(Path(t.path).name for t in luigi.task.flatten(self.input()))
        inputs = [path for path in self.dataset_inputs() if path.exists()]
        if inputs:
            params["dataset_files"] = files_digest(self.dataset_root(), inputs, self.digest_cache())
        settings = self.settings()
        if settings is not None:
            params["settings"] = {type(settings).__name__: dataclasses.asdict(settings)}
        params["code"] = code_version(type(self).__module__)
        params["libraries"] = library_versions(self.libraries)
        return params

    def config_id(self, params: dict | None = None) -> str:
        """Recomputed on each call (file digests are cached by their stat), so a dataset changed
        between two builds in one process gets new ids, but once per completeness sweep;
        `params`: config_params already taken."""
        if params is not None:
            return config_digest({"stage": self.stage, "params": params})
        ids = getattr(_checks, "ids", None)
        if ids is None:
            return config_digest({"stage": self.stage, "params": self.config_params()})
        if self.task_id not in ids:
            ids[self.task_id] = config_digest({"stage": self.stage, "params": self.config_params()})
        return ids[self.task_id]

    def output(self, params: dict | None = None) -> StageTarget:
        return StageTarget(str(self.run_dir() / f"{self.stage}-{self.config_id(params)}"))

    def input_dir(self, key: str) -> Path:
        return Path(self.input()[key].path)

    def complete(self) -> bool:
        """This stage's folder is whole, it was built from the upstream folders that are there now,
        and those are complete too: a stage damaged or missing anywhere in the chain reruns, and so
        does every stage after it. One sweep (the outermost call and the calls it makes) answers
        each task once, so a chain's check stays a stat per file."""
        with completeness_sweep():
            if self.task_id not in _checks.answers:
                _checks.answers[self.task_id] = self.is_current(Path(self.output().path))
            return _checks.answers[self.task_id]

    def is_current(self, folder: Path) -> bool:
        """See complete(): whole, built from the upstream folders as they are, those complete."""
        verify = self.verify and (str(folder), record_digest(folder)) not in _verified
        record = _read_record(folder)
        damage = folder_damage(folder, verify, record)
        if damage:
            if folder.is_dir():
                tell_damage(self.stage, folder, damage)
            return False
        if verify:
            _verified.add((str(folder), record_digest(folder)))
        if not all(task.complete() for task in luigi.task.flatten(self.requires())):
            return False
        return record.get("upstream") == self.upstream_records()

    def upstream_records(self) -> dict[str, str | None]:
        """The builds of the upstream folders it reads (record_digest), by folder name."""
        return {Path(t.path).name: record_digest(Path(t.path)) for t in luigi.task.flatten(self.input())}

    def run(self):
        params = self.config_params()  # once: the folder's id and its stage.json say the same
        target = Path(self.output(params).path)
        started, started_at = time.perf_counter(), time.time()
        quiet_colmap()
        claim_run_dir(self.run_dir(), self.dataset_root())
        with build_folder(target, self.is_current, self.stage) as out_dir:
            if out_dir is None:
                log.info("%s: %s was finished by another process", self.stage, target)
                return
            log.info("%s: %s -> %s", self.stage, self.dataset_root().name, target)
            upstream = self.upstream_records()
            summary = self.build(out_dir) or {}
            wall_seconds = time.perf_counter() - started
            seconds = wall_seconds + self.work_seconds()
            write_json(out_dir / STAGE_RECORD, {"stage": self.stage, "config_id": self.config_id(params),
                                                 "files": folder_files(out_dir), "upstream": upstream,
                                                 "params": params, "seconds": seconds,
                                                 "wall_seconds": wall_seconds, "summary": summary,
                                                 "built": {"host": socket.gethostname(), "pid": os.getpid(),
                                                           "started": started_at, "finished": time.time(),
                                                           "peak_rss_mib": peak_rss_mib()}})
        log.info("%s: done in %.1f s", self.stage, wall_seconds)

    def work_seconds(self) -> float:
        """Seconds of this stage's work done outside its own run (`tasks.blocks`): its record's
        `seconds` is its work, wall time and these, `wall_seconds` its own run's."""
        return 0.0

    def on_failure(self, exception):
        """Record the error beside the dataset's results (the nightly batch reports it); a user's
        mistake or a fault of the machine is its message alone, anything else keeps its traceback."""
        return record_failure(self.run_dir(), self.stage, exception) or super().on_failure(exception)

    def build(self, out_dir: Path) -> dict | None:
        """Write the stage's results into out_dir; return a small summary for stage.json."""
        raise NotImplementedError

    def step(self, what: str) -> Progress:
        """The progress of one step of `build` (`what`: "images segmented"), the callback its core
        takes: a live line or log lines, and the percentage and ETA in luigid's UI."""
        return Progress(self.stage, what, scheduler=self.tell_scheduler, live=terminal())

    def tell_scheduler(self, percentage: float, message: str) -> None:
        if self.set_progress_percentage is not None:  # None unless a Luigi worker runs the task
            self.set_status_message(message)  # first, so no one sees a percentage without its message
            self.set_progress_percentage(percentage)


def quiet_colmap() -> None:
    """COLMAP logs every bundle adjustment at INFO; our stages log their own progress, so keep
    COLMAP to warnings and errors."""
    import pycolmap
    pycolmap.logging.minloglevel = pycolmap.logging.WARNING


def peak_rss_mib() -> float:
    """The largest resident set this process has had so far (MiB): in a stage's record, what the
    process had reached when the stage finished, so the stage that raised it is the one to look at."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def stage_record(stage_dir: Path) -> dict:
    """The stage.json that Stage.run wrote: parameters, seconds and summary."""
    return read_json(Path(stage_dir) / STAGE_RECORD)
