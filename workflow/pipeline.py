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

from data.dataset import IMAGE_EXTENSIONS, Dataset, find_child
from data.io import InputError, ReportedFailure, read_json, write_json, write_table, write_text
from tasks.base import FAILURE_FILE
from tasks.cache import config_digest, tree_digest, writing_into
from tasks.compare import COMPARISON_INDEX, Comparison, publish_comparison
from tasks.evaluate import REPORT, publish_report
from tasks.evaluate_segmentation import publish_segmentation_report
from tasks.prune import prune
from tasks.ingest import IngestedImages
from tasks.params import ParameterError, at_least, checked, output_parameter
from tasks.report import REPORT_HTML, ComparisonReport, Report, report_page_path
from tasks.report.page import summary_page
from tasks.segment import Segment
from workflow.entry import CheckInputs, PublishingEntry, entry_task
from workflow.logs import StatusRelay

log = logging.getLogger("semantic_photogrammetry")

SUMMARY_SCHEMA = pa.schema([("name", pa.string()), ("status", pa.string()),
                            ("error", pa.string()), ("report", pa.string())])


@entry_task
@luigi.util.inherits(Report)
class FullPipeline(PublishingEntry):
    """Every stage for one dataset; publishes OUTPUT/<dataset name>/report.json and report.html."""

    stage_class = Report
    index_name = REPORT  # the contract publishes Evaluate's report under its own name

    def publish(self, report_dir: Path, destination: Path) -> None:
        publish_report_and_page(self.stage_task(), self.stage_task(), destination)

    def complete(self) -> bool:
        """The report names the current run (CompareSemantics' page of the same run counts: it
        holds this page and the comparison), and the page is there."""
        return super().complete() and self.index_path().with_name(REPORT_HTML).is_file()

    def chain_complete(self) -> bool:
        """The Report and its chain; where CompareSemantics published the page of this run, the
        Report's own folder was never built: the stages it requires, and their chains."""
        run = self.stage_task()
        try:
            page_id = read_json(self.index_path()).get("page_id")
        except (OSError, ValueError):
            return False
        if page_id == run.config_id():
            return run.complete()
        return all(task.complete() for task in luigi.task.flatten(run.requires()))


def publish_report_and_page(run: Report, page_stage: Report, destination: Path) -> None:
    """report.json at destination: Evaluate's, its `config_id` the run's Report id, its `page_id`
    the id of the stage whose report.html is published beside it (the Report itself, or a
    ComparisonReport of the same run); the page first, so a report never names a missing page."""
    page = destination.with_name(REPORT_HTML)
    write_text(page, report_page_path(Path(page_stage.output().path)).read_text(encoding="utf-8"))
    publish_report(Path(run.input()["evaluate"].path), destination, run.dataset_root(),
                   run.config_id(), {"report_html": page}, page_id=page_stage.config_id())


@entry_task
@luigi.util.inherits(ComparisonReport)
class CompareSemantics(PublishingEntry):
    """Semantic run and no-semantics baseline (per feature type), compared; publishes
    OUTPUT/<dataset name>/comparison.json, and the run of these parameters as FullPipeline
    publishes it (report.json), with a report.html that holds the comparison too."""

    stage_class = Comparison
    index_name = COMPARISON_INDEX

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.feature_type not in self.feature_types:
            raise ParameterError(f"--feature-type {self.feature_type} is not one of --feature-types "
                                 f"{list(self.feature_types)}: report.html shows the --feature-type run beside the "
                                 f"comparison; pass --feature-type {self.feature_types[0]} or add "
                                 f"{self.feature_type} to --feature-types")

    def report_task(self) -> ComparisonReport:
        return self.clone(ComparisonReport, output_root=self.output)

    def complete(self) -> bool:
        """comparison.json current, and report.json with this comparison's page."""
        try:
            page_id = read_json(self.index_path().with_name(REPORT)).get("page_id")
        except (OSError, ValueError):
            return False
        return (page_id == self.report_task().config_id() and self.index_path().with_name(REPORT_HTML).is_file()
                and super().complete())

    def run(self):
        yield from super().run()
        page_stage = self.report_task()
        yield page_stage
        with writing_into(self.index_path().parent):
            publish_report_and_page(self.clone(Report, output_root=self.output), page_stage,
                                    self.index_path().with_name(REPORT))

    def publish(self, stage_dir: Path, destination: Path) -> None:
        publish_comparison(stage_dir, destination)


@entry_task
@luigi.util.inherits(Report)
class EvaluateSegmentation(PublishingEntry):
    """Score a segmenter on a dataset with labels/: OUTPUT/<dataset>/segmentation_report.json,
    with the confusion matrix beside it (Parquet and PNG). It takes every pipeline parameter and
    uses those of Ingest and Segment."""

    stage_class = Segment
    index_name = "segmentation_report.json"

    def requires(self):
        return self.clone(CheckInputs, output_root=self.output, needs_labels=True)

    def index_id(self) -> str:
        """Segment's id and the labels it is scored against (Segment reads them only for gt)."""
        segment = self.stage_task()
        return config_digest({"segment": segment.config_id(),
                              "labels": tree_digest(segment.dataset_reader().labels_dir, segment.digest_cache())})

    def publish(self, segment_dir: Path, destination: Path) -> None:
        segment = self.stage_task()
        images = IngestedImages(Path(segment.requires()["ingest"].output().path))
        publish_segmentation_report(segment.dataset_reader(), images, segment_dir, self.segmenter,
                                    self.index_id(), destination)


@luigi.util.inherits(Report)
class DatasetRun(luigi.Task):
    """FullPipeline for one dataset of a batch, run so that its failure is recorded, not raised:
    one bad dataset must not stop the others. Done when the dataset's pipeline is complete, or
    when this batch (`batch_id`, one per process) already tried it; so the next nightly run retries
    failed datasets. Under `luigid`, workers share a batch dataset by dataset."""

    batch_id = luigi.Parameter(significant=False)

    def pipeline_task(self) -> FullPipeline:
        return self.clone(FullPipeline, output=self.output_root)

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
            with StatusRelay(self).attached():
                result = luigi.build([task], local_scheduler=True, detailed_summary=True)
            if not task.complete():
                error = _failure_message(task) or result.summary_text
        except Exception as err:  # the batch records any failure of one dataset and goes on
            error = f"{type(err).__name__}: {err}\n{traceback.format_exc()}"
        write_json(self.output().path, {"status": "failed" if error else "ok", "error": error,
                                        "batch_id": self.batch_id})


def _failure_message(task: FullPipeline) -> str | None:
    path = task.index_path().with_name(FAILURE_FILE)
    return read_json(path)["error"] if path.is_file() else None


def survey_folders(root: Path) -> tuple[list[Path], dict[str, str]]:
    """The dataset folders under a survey root (an images/ folder in any letter case), and the
    folders that hold photos but no images/ folder, each with what to do."""
    if not root.is_dir():
        raise InputError(f"survey root {root} is not a folder: pass --survey-root PATH of the folder that holds "
                         "the dataset folders")
    datasets, misplaced = [], {}
    for folder in sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")):
        if Dataset(folder).images_dir.is_dir():
            datasets.append(folder)
        elif any(p.suffix.lower() in IMAGE_EXTENSIONS for p in folder.iterdir() if p.is_file()):
            misplaced[folder.name] = (f"{folder} holds photos but no images/ folder: move them into "
                                      f"{find_child(folder, 'images')}")
        else:
            log.info("batch: %s has no images/ folder; not a dataset, left out", folder)
    if not datasets and not misplaced:
        raise InputError(f"no dataset folders under {root}: each needs an images/ folder "
                         f"with photos ({', '.join(sorted(IMAGE_EXTENSIONS))})")
    return datasets, misplaced


@luigi.util.inherits(Report)
class BatchPipeline(luigi.Task):
    """FullPipeline for every dataset folder under survey_root, with the same pipeline parameters;
    OUTPUT/summary.json and .parquet.

    Finished datasets are skipped; failed ones are retried on the next run. The command exits
    non-zero when any dataset failed, after writing the summary."""

    dataset = None  # the datasets are the survey root's folders
    output_root = None
    survey_root = luigi.Parameter(description="folder whose sub-folders are datasets (each with images/)")
    output = output_parameter()
    batch_id = luigi.Parameter(default=f"{os.getpid()}-{time.time()}", significant=False, visibility=ParameterVisibility.PRIVATE)

    def folders(self) -> tuple[list[Path], dict[str, str]]:
        return survey_folders(Path(self.survey_root).expanduser().resolve())

    def requires(self):
        try:
            datasets = self.folders()[0]
        except InputError:
            return []  # run() says what is wrong, in one line
        return [self.clone(DatasetRun, dataset=str(d), output_root=self.output) for d in datasets]

    def summary_path(self) -> Path:
        return Path(self.output) / "summary.json"

    def complete(self) -> bool:
        """The summary lists exactly today's datasets, and every one of them is done."""
        path = self.summary_path()
        try:
            datasets, misplaced = self.folders()
        except InputError:
            return False
        if not path.is_file() or not path.with_suffix(".html").is_file() or misplaced:
            return False
        listed = {row["name"] for row in read_json(path)["datasets"]}
        return listed == {d.name for d in datasets} and all(t.pipeline_task().complete() for t in self.requires())

    def write_summary_page(self, rows: list[dict]) -> None:
        """summary.html beside summary.json: each dataset's key figures, linked to its report.html."""
        root = Path(self.output)
        reports, page_rows = {}, []
        for row in rows:
            page_row = dict(row)
            if row["report"]:
                reports[row["name"]] = read_json(root / row["report"])
                page = (root / row["report"]).with_name(REPORT_HTML)
                page_row["report_html"] = str(page.relative_to(root)) if page.is_file() else None
            page_rows.append(page_row)
        with writing_into(root):
            write_text(self.summary_path().with_suffix(".html"), summary_page(page_rows, reports))

    def run(self):
        rows = []
        self.folders()  # a missing or empty survey root stops here, named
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
        for name, error in self.folders()[1].items():
            rows.append({"name": name, "status": "failed", "report": None, "error": error})
        rows.sort(key=lambda row: row["name"])
        self.write_summary_page(rows)  # first: complete() looks for summary.json, the last written
        write_table(self.summary_path().with_suffix(".parquet"),
                    {k: [r[k] for r in rows] for k in SUMMARY_SCHEMA.names}, SUMMARY_SCHEMA)
        write_json(self.summary_path(), {"datasets": rows})
        failed = [r["name"] for r in rows if r["status"] == "failed"]
        if failed:
            raise ReportedFailure(f"{len(failed)} of {len(rows)} datasets failed ({', '.join(failed)}): "
                                  f"see {self.summary_path()}")


class Prune(luigi.Task):
    """Remove the stage folders under --output that no kept result needs (tasks.prune): those the
    published reports name, the --keep-last most recent reports of each dataset and the chains they
    were built from stay; a dataset that a run holds is left as it is. --dry-run only says what
    would go and how much it would free. It runs whenever it is asked to."""

    output = output_parameter()
    keep_last = checked(luigi.IntParameter, "keep_last", 1, at_least(0), "3",
                        description="keep also the chains of this many most recent reports per dataset")
    dry_run = luigi.BoolParameter(default=False, description="say what would be removed, remove nothing")
    _done = False

    def complete(self) -> bool:
        return self._done

    def run(self):
        root = Path(self.output).expanduser()
        if not root.is_dir():
            raise InputError(f"--output {root} is not a folder of results; pass the --output your runs write to")
        plans = prune(root, self.keep_last, self.dry_run)
        log.info("prune: %d datasets (%d in use, left as they are), %d stage folders %s, %.1f MB",
                 len(plans), sum(p.busy for p in plans), sum(len(p.remove) for p in plans),
                 "would be removed" if self.dry_run else "removed", sum(p.freed for p in plans) / 1e6)
        self._done = True
