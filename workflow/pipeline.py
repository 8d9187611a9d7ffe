"""The whole run for one dataset (FullPipeline) and the nightly batch over many (BatchPipeline)."""
from __future__ import annotations

import logging
import os
import time
import traceback
from pathlib import Path

import luigi
import luigi.util
from luigi.parameter import ParameterVisibility
import pyarrow as pa

from data.dataset import IMAGE_EXTENSIONS
from data.io import read_json, write_json, write_table
from tasks.base import PublishingEntry, entry_task, output_parameter
from tasks.evaluate import Evaluate, publish_report

log = logging.getLogger("semantic_photogrammetry")

SUMMARY_SCHEMA = pa.schema([("name", pa.string()), ("status", pa.string()),
                            ("error", pa.string()), ("report", pa.string())])


@entry_task
@luigi.util.inherits(Evaluate)
class FullPipeline(PublishingEntry):
    """Every stage for one dataset; publishes OUTPUT/<dataset name>/report.json."""

    stage_class = Evaluate
    index_name = "report.json"

    def publish(self, stage_dir: Path, destination: Path) -> None:
        publish_report(stage_dir, destination)


class DatasetRun(luigi.Task):
    """FullPipeline for one dataset of a batch, run so that its failure is recorded, not raised:
    one bad dataset must not stop the others. Done when the dataset's pipeline is complete, or
    when this batch (`batch_id`, one per process) already tried it; so the next nightly run retries
    failed datasets. Under `luigid`, workers share a batch dataset by dataset."""

    dataset = luigi.Parameter()
    output_root = luigi.Parameter()
    batch_id = luigi.Parameter(significant=False)

    def pipeline_task(self) -> FullPipeline:
        return FullPipeline(dataset=self.dataset, output=self.output_root)

    def output(self) -> luigi.LocalTarget:
        return luigi.LocalTarget(str(self.pipeline_task().index_path().with_name("status.json")))

    def complete(self) -> bool:
        if self.pipeline_task().complete():
            return True
        path = Path(self.output().path)
        return path.is_file() and read_json(path).get("batch_id") == self.batch_id

    def run(self):
        task = self.pipeline_task()
        error = None
        try:
            result = luigi.build([task], local_scheduler=True, detailed_summary=True)
            if not task.complete():
                error = _failure_message(task) or result.summary_text
        except Exception as err:  # the batch records any failure of one dataset and goes on
            error = f"{type(err).__name__}: {err}\n{traceback.format_exc()}"
        write_json(self.output().path, {"status": "failed" if error else "ok", "error": error,
                                        "batch_id": self.batch_id})


def _failure_message(task: FullPipeline) -> str | None:
    path = task.index_path().with_name("failure.json")
    return read_json(path)["error"] if path.is_file() else None


class BatchPipeline(luigi.Task):
    """FullPipeline for every dataset folder under survey_root; OUTPUT/summary.json and .parquet.

    Finished datasets are skipped; failed ones are retried on the next run. The command exits
    non-zero when any dataset failed, after writing the summary."""

    survey_root = luigi.Parameter(description="folder whose sub-folders are datasets (each with images/)")
    output = output_parameter()
    batch_id = luigi.Parameter(default=f"{os.getpid()}-{time.time()}", significant=False, visibility=ParameterVisibility.PRIVATE)

    def dataset_dirs(self) -> list[Path]:
        root = Path(self.survey_root).expanduser().resolve()
        if not root.is_dir():
            raise FileNotFoundError(f"survey root {root} does not exist: pass --survey-root PATH")
        dirs = sorted(d for d in root.iterdir() if (d / "images").is_dir())
        if not dirs:
            raise FileNotFoundError(f"no dataset folders under {root}: each needs an images/ folder "
                                    f"with photos ({', '.join(sorted(IMAGE_EXTENSIONS))})")
        return dirs

    def requires(self):
        return [DatasetRun(dataset=str(d), output_root=self.output, batch_id=self.batch_id)
                for d in self.dataset_dirs()]

    def summary_path(self) -> Path:
        return Path(self.output) / "summary.json"

    def complete(self) -> bool:
        path = self.summary_path()
        if not path.is_file():
            return False
        return all(task.pipeline_task().complete() for task in self.requires())

    def run(self):
        rows = []
        for run in self.requires():
            pipeline = run.pipeline_task()
            name = Path(run.dataset).name
            if pipeline.complete():
                report = str(pipeline.index_path().relative_to(Path(self.output)))
                rows.append({"name": name, "status": "ok", "error": None, "report": report})
            else:
                status = read_json(run.output().path) if Path(run.output().path).is_file() else {}
                rows.append({"name": name, "status": "failed", "report": None,
                             "error": status.get("error") or "did not run"})
        write_json(self.summary_path(), {"datasets": rows})
        write_table(self.summary_path().with_suffix(".parquet"),
                    {k: [r[k] for r in rows] for k in SUMMARY_SCHEMA.names}, SUMMARY_SCHEMA)
        failed = [r["name"] for r in rows if r["status"] == "failed"]
        if failed:
            raise RuntimeError(f"{len(failed)} of {len(rows)} datasets failed ({', '.join(failed)}): "
                               f"see {self.summary_path()}")
