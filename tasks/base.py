"""What every stage task shares: parameters from luigi.cfg, configuration ids, atomic output folders.

A stage's output is one folder, `OUTPUT/<dataset name>/<stage>-<config id>/`, built under a
temporary name and renamed when complete, so a killed run leaves nothing a rerun takes as done.
The config id hashes the task's significant parameters and the folder names (so the config
ids) of the stages it requires: a changed parameter, or a changed model behind one, reruns exactly
the stages downstream of it. Stage classes inherit the parameters of the stages they require
(`luigi.util.inherits`) so that `clone()` can build those.
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from pathlib import Path

import luigi

from data.dataset import Dataset
from data.io import read_json, write_json

log = logging.getLogger("semantic_photogrammetry")

# Parameters that locate results but do not change them.
UNHASHED_PARAMS = frozenset({"output_root"})


def shared_parameter(param_cls, name: str, default, **kwargs) -> luigi.Parameter:
    """A parameter that many stages share, its default taken from luigi.cfg's [pipeline] section
    (read when the stages are imported), else `default`. Luigi's own per-task sections would
    need the value repeated for every stage that takes it."""
    value = luigi.configuration.get_config().get("pipeline", name, None)
    if value is not None:
        default = param_cls(**kwargs).parse(value)
    return param_cls(default=default, **kwargs)


def semantic_parameter() -> luigi.BoolParameter:
    """`--semantic false` runs the no-semantics baseline: no label constraint, no masks."""
    return shared_parameter(luigi.BoolParameter, "semantic", True, parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                            description="false: the no-semantics baseline (no label constraint, no masks)")


class Stage(luigi.Task):
    """A pipeline stage over one dataset; subclasses set `stage` and implement `build(out_dir)`."""

    stage: str = ""

    dataset = shared_parameter(luigi.Parameter, "dataset", "",
                               description="dataset folder; empty: the built-in synthetic scene")
    output_root = shared_parameter(luigi.Parameter, "output", "output",
                                   description="folder that receives OUTPUT/<dataset name>/...")

    def dataset_root(self) -> Path:
        if self.dataset:
            return Path(self.dataset).expanduser().resolve()
        from tasks.builtin_scene import BuiltinScene
        return BuiltinScene(output_root=self.output_root).dataset_root()

    def dataset_reader(self) -> Dataset:
        return Dataset(self.dataset_root())

    def run_dir(self) -> Path:
        return Path(self.output_root) / self.dataset_root().name

    def config_params(self) -> dict:
        params = self.to_str_params(only_significant=True)
        for name in UNHASHED_PARAMS:
            params.pop(name, None)
        params["dataset"] = str(self.dataset_root())
        params["requires"] = sorted(Path(t.path).name for t in luigi.task.flatten(self.input()))
        return params

    def config_id(self) -> str:
        if not hasattr(self, "_config_id"):
            blob = json.dumps({"stage": self.stage, "params": self.config_params()}, sort_keys=True)
            self._config_id = hashlib.sha1(blob.encode()).hexdigest()[:10]
        return self._config_id

    def output(self) -> luigi.LocalTarget:
        return luigi.LocalTarget(str(self.run_dir() / f"{self.stage}-{self.config_id()}"))

    def input_dir(self, key: str) -> Path:
        return Path(self.input()[key].path)

    def run(self):
        target = Path(self.output().path)
        for stale in target.parent.glob(f"{target.name}-luigi-tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)  # left by a killed run
        started = time.perf_counter()
        quiet_colmap()
        log.info("%s: %s -> %s", self.stage, self.dataset_root().name, target)
        with self.output().temporary_path() as tmp:
            out_dir = Path(tmp)
            out_dir.mkdir(parents=True)
            try:
                summary = self.build(out_dir) or {}
            except BaseException:
                shutil.rmtree(out_dir, ignore_errors=True)  # nothing half-written stays behind
                raise
            seconds = time.perf_counter() - started
            write_json(out_dir / "stage.json", {"stage": self.stage, "config_id": self.config_id(),
                                                 "params": self.config_params(),
                                                 "seconds": seconds, "summary": summary})
        log.info("%s: done in %.1f s", self.stage, seconds)

    def on_failure(self, exception):
        """Record the error beside the dataset's results (the nightly batch reports it)."""
        write_json(self.run_dir() / "failure.json", {"stage": self.stage, "error": f"{self.stage}: {exception}"})
        return super().on_failure(exception)

    def build(self, out_dir: Path) -> dict | None:
        """Write the stage's results into out_dir; return a small summary for stage.json."""
        raise NotImplementedError

    def progress(self, done: int, total: int, message: str = "") -> None:
        """Report progress in the log and to the Luigi scheduler's UI."""
        percent = 100.0 * done / max(total, 1)
        log.info("%s: %d/%d %s", self.stage, done, total, message)
        self.set_progress_percentage(percent)
        self.set_status_message(f"{done}/{total} {message}")


def entry_task(cls):
    """Make an inheriting task an entry point: it takes `--output` (the contract's name) where
    stages take `output_root`. Luigi names a task's targets `output()`, so an entry task never
    uses that method (the parameter shadows it) and defines complete() itself."""
    cls.output_root = None  # drop the parameter that `inherits` copied; `output` replaces it
    return cls


def output_parameter() -> luigi.Parameter:
    return shared_parameter(luigi.Parameter, "output", "output", description="output folder")


class PublishingEntry(luigi.Task):
    """An entry task around one stage: it publishes an index file (`index_name`) of that stage's
    results at OUTPUT/<dataset name>/, and is complete when the index there carries the stage's
    current config id. Subclasses set `stage_class` and `index_name`, decorate themselves with
    `entry_task` and `inherits(stage_class)`, and implement `publish(stage_dir, destination)`."""

    stage_class: type = Stage
    index_name: str = ""

    output = output_parameter()

    def stage_task(self) -> Stage:
        return self.clone(self.stage_class, output_root=self.output)

    def requires(self):
        return self.stage_task()

    def index_path(self) -> Path:
        return self.stage_task().run_dir() / self.index_name

    def complete(self) -> bool:
        path = self.index_path()
        return path.is_file() and read_json(path).get("config_id") == self.stage_task().config_id()

    def run(self):
        self.publish(Path(self.stage_task().output().path), self.index_path())

    def publish(self, stage_dir: Path, destination: Path) -> None:
        raise NotImplementedError


def quiet_colmap() -> None:
    """COLMAP logs every bundle adjustment at INFO; our stages log their own progress, so keep
    COLMAP to warnings and errors."""
    import pycolmap
    pycolmap.logging.minloglevel = pycolmap.logging.WARNING


def stage_record(stage_dir: Path) -> dict:
    """The stage.json that Stage.run wrote: parameters, seconds and summary."""
    return read_json(Path(stage_dir) / "stage.json")
