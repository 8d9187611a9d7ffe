"""Prune: remove the stage folders that no kept result needs.

Every configuration run on a dataset leaves its stage folders in OUTPUT/<dataset>/ (about 100 MB
for 5 photos), and nothing else removes them. A folder is kept when a published index there
(report.json, comparison.json, segmentation_report.json) names it, when it belongs to one of the
`keep_last` most recently built reports (report-*, comparison_report-*), or when a kept folder was
built from it: each stage.json records the upstream folders it read (`upstream`, tasks.base),
blocks included, so the chain of a kept report is walked to its first stage.

Nothing is removed from a dataset while a run holds its run lock (tasks.base.hold_run_lock): a run
in progress may still read a folder that no report names yet.
"""
from __future__ import annotations

import fcntl
import json
import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from data.io import read_json
from tasks.base import CLAIM_FILE, RUN_LOCK, STAGE_RECORD
from tasks.cache import ID_LENGTH

log = logging.getLogger("semantic_photogrammetry")

STAGE_FOLDER = re.compile(rf"^[a-z_]+-[0-9a-f]{{{ID_LENGTH}}}$")
REPORT_STAGES = ("report", "comparison_report")
INDEX_FILES = ("report.json", "comparison.json", "segmentation_report.json")


@dataclass
class DatasetPlan:
    run_dir: Path
    keep: list[Path] = field(default_factory=list)
    remove: list[Path] = field(default_factory=list)
    busy: bool = False                     # a run holds the dataset: nothing is removed
    freed: int = 0                         # bytes that removing `remove` frees (bytes_freed)


def bytes_freed(folders: list[Path]) -> int:
    """Bytes that removing `folders` frees: a file counts once all its hard links are among them
    (a stage links its blocks' files: removing one of the two frees nothing)."""
    links: dict[tuple[int, int], list] = {}
    for folder in folders:
        for path in folder.rglob("*"):
            if path.is_file() and not path.is_symlink():
                st = path.stat()
                entry = links.setdefault((st.st_dev, st.st_ino), [0, st.st_nlink, st.st_size])
                entry[0] += 1
    return sum(size for seen, nlink, size in links.values() if seen >= nlink)


def _names_in(value) -> set[str]:
    """Stage folder names mentioned in an index's strings (artefact paths, folder names)."""
    if isinstance(value, dict):
        return set().union(*map(_names_in, value.values())) if value else set()
    if isinstance(value, list):
        return set().union(*map(_names_in, value)) if value else set()
    if isinstance(value, str):
        return {part for part in Path(value).parts if STAGE_FOLDER.match(part)}
    return set()


def _record(folder: Path) -> dict:
    try:
        record = read_json(folder / STAGE_RECORD)
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def plan_dataset(run_dir: Path, keep_last: int) -> DatasetPlan:
    """Which stage folders of OUTPUT/<dataset> are kept and which are removed (nothing is done)."""
    plan = DatasetPlan(run_dir)
    folders = {p.name: p for p in run_dir.iterdir() if p.is_dir() and STAGE_FOLDER.match(p.name)}
    roots = set()
    for index in INDEX_FILES:
        try:
            data = json.loads((run_dir / index).read_text())
        except (OSError, ValueError):
            continue
        roots |= _names_in(data)
        if index == "report.json":
            roots |= {f"report-{data.get('config_id')}", f"report-{data.get('page_id')}",
                      f"comparison_report-{data.get('page_id')}"}
    reports = sorted((p for name, p in folders.items() if name.split("-")[0] in REPORT_STAGES),
                     key=lambda p: _record(p).get("built", {}).get("finished", 0), reverse=True)
    roots |= {p.name for p in reports[:max(0, keep_last)]}
    keep, todo = set(), [name for name in roots if name in folders]
    while todo:
        name = todo.pop()
        if name in keep:
            continue
        keep.add(name)
        todo += [n for n in _record(folders[name]).get("upstream", {}) if n in folders]
    plan.keep = sorted(folders[n] for n in keep)
    plan.remove = sorted(p for name, p in folders.items() if name not in keep)
    plan.freed = bytes_freed(plan.remove)
    return plan


def dataset_dirs(output_root: Path) -> list[Path]:
    """The results folders under OUTPUT: those a run has claimed (dataset.json)."""
    return sorted(p for p in Path(output_root).iterdir() if (p / CLAIM_FILE).is_file())


def prune(output_root: Path, keep_last: int = 1, dry_run: bool = False) -> list[DatasetPlan]:
    """Remove, per dataset under output_root, the stage folders that plan_dataset does not keep,
    unless a run holds that dataset (then it is left as it is and said so)."""
    plans = []
    for run_dir in dataset_dirs(output_root):
        lock_path = run_dir / RUN_LOCK
        lock_path.parent.mkdir(parents=True, exist_ok=True)
        with open(lock_path, "a+") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                plan = DatasetPlan(run_dir, busy=True)
                plans.append(plan)
                log.warning("prune: a run is in progress on %s; left as it is (prune again when it ends)", run_dir)
                continue
            plan = plan_dataset(run_dir, keep_last)
            plans.append(plan)
            verb = "would remove" if dry_run else "removing"
            log.info("prune: %s: keeping %d stage folders, %s %d (%.1f MB)", run_dir, len(plan.keep), verb,
                     len(plan.remove), plan.freed / 1e6)
            for folder in plan.remove:
                log.info("prune: %s %s", verb, folder.name)
                if not dry_run:
                    shutil.rmtree(folder)
    return plans
