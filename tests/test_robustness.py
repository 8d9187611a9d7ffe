"""The command line as a nightly job meets it: kills and Ctrl-C mid-stage, two runs racing on one
output, a real luigid with two workers, a full disk, a read-only output, a mistyped parameter."""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

REPO_ROOT = Path(__file__).resolve().parents[1]
LUIGI = str(Path(sys.executable).with_name("luigi"))
STAGES = ("ingest", "segment", "features", "match", "mask", "sfm", "mvs", "transfer", "diffusion", "geometry", "mesh",
          "evaluate", "report")
BLOCKS = ("segment_block", "features_block", "mvs_block")  # the folders of stages that run in blocks
# What differs between two runs of the same inputs: the clock, and where the dataset lies.
RUN_SPECIFIC = ("timings_s", "dataset_path")


def pipeline_args(dataset: Path, output: Path, *extra: str) -> list[str]:
    return [LUIGI, "--module", "workflow", "FullPipeline", "--dataset", str(dataset), "--output", str(output),
            "--segmenter", "gt", "--max-image-size", "320", *extra]


def default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def start(args: list[str], log: Path) -> subprocess.Popen:
    """The run in a session of its own, with Ctrl-C at its default: a suite started in the
    background by a shell without job control inherits SIGINT ignored, and Python then leaves it
    ignored, so a Ctrl-C test would see a run that nothing can interrupt."""
    return subprocess.Popen(args, cwd=REPO_ROOT, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True, preexec_fn=default_sigint)


def finish(args: list[str], log: Path, timeout: float = 300) -> tuple[int, str]:
    process = start(args, log)
    code = process.wait(timeout)
    return code, log.read_text()


def comparable(report: dict) -> dict:
    return {key: value for key, value in report.items() if key not in RUN_SPECIFIC}


def finished_stages(run_dir: Path) -> dict[str, int]:
    """Stage folder -> mtime of its stage.json (written last), for the folders that are whole."""
    return {p.parent.name: p.stat().st_mtime_ns for p in run_dir.glob("*-*/stage.json")}


@pytest.fixture(scope="module")
def dataset(small_scene, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("robust") / "facade"
    shutil.copytree(small_scene, root)
    return root


@pytest.fixture(scope="module")
def finished_output(dataset, tmp_path_factory) -> Path:
    """The output folder of an uninterrupted run (not to be changed: copy it)."""
    output = tmp_path_factory.mktemp("reference")
    code, log = finish(pipeline_args(dataset, output, "--local-scheduler"), output / "log.txt")
    assert code == 0, log
    return output


@pytest.fixture(scope="module")
def reference(dataset, finished_output) -> dict:
    """An uninterrupted run's report."""
    return json.loads((finished_output / dataset.name / "report.json").read_text())


@pytest.mark.parametrize("stage, sig", [("match", signal.SIGKILL), ("mvs_block", signal.SIGKILL), ("mvs", signal.SIGKILL),
                                        ("sfm", signal.SIGINT), ("transfer", signal.SIGINT)])
def test_stopped_mid_stage_then_rerun(dataset, reference, tmp_path, stage, sig):
    """kill -9 or Ctrl-C while a stage is being built; the rerun builds only the stages that were
    not finished, leaves no temporary folder, and its report equals an uninterrupted run's."""
    output = tmp_path / "out"
    run_dir = output / dataset.name
    process = start(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "first.txt")
    deadline = time.monotonic() + 240
    while not list(run_dir.glob(f".{stage}-*.tmp-*")):
        assert process.poll() is None, f"the run ended before {stage} started"
        assert time.monotonic() < deadline, f"{stage} never started"
        time.sleep(0.01)
    os.killpg(process.pid, sig)
    process.wait(60)
    assert process.returncode != 0
    if sig == signal.SIGINT:
        first = (tmp_path / "first.txt").read_text()
        assert "interrupted (Ctrl-C)" in first and "Traceback" not in first, first[-3000:]
    assert not list(run_dir.glob(f"{stage}-*")), f"a stopped {stage} must not look finished"
    before = finished_stages(run_dir)

    code, log = finish(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "rerun.txt")
    assert code == 0, log
    after = finished_stages(run_dir)
    assert all(after[name] == mtime for name, mtime in before.items()), "a finished stage ran again"
    rebuilt = {name.split("-")[0] for name in set(after) - set(before)}
    assert rebuilt == set(STAGES + BLOCKS) - {name.split("-")[0] for name in before}
    assert stage in rebuilt
    assert not list(run_dir.glob(".*.tmp-*")), "a temporary folder was left behind"
    report = json.loads((run_dir / "report.json").read_text())
    assert comparable(report) == comparable(reference)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


DOWNSTREAM_OF_SFM = {"sfm", "mvs_block", "mvs", "transfer", "diffusion", "geometry", "mesh", "evaluate",
                     "report"}


@pytest.mark.parametrize("stage, damage, rebuilt", [
    ("sfm", lambda folder, run_dir: (folder / "sparse.ply").unlink(), DOWNSTREAM_OF_SFM),
    ("segment", lambda folder, run_dir: _truncate(sorted((folder / "labels").iterdir())[0]), None),
    ("mvs", lambda folder, run_dir: shutil.rmtree(folder), DOWNSTREAM_OF_SFM - {"sfm", "mvs_block"}),
    ("diffusion", lambda folder, run_dir: (_truncate(folder / "dense_labeled.ply"), (run_dir / "report.json").unlink()),
     {"diffusion", "geometry", "mesh", "evaluate", "report"}),
    ("report", lambda folder, run_dir: (folder / "report.html").unlink(), {"report"}),
], ids=["sfm-file-deleted", "segment-map-cut", "mvs-folder-deleted", "diffusion-ply-cut", "report-page-deleted"])
def test_a_damaged_stage_is_rebuilt_with_every_stage_after_it(dataset, finished_output, reference, tmp_path,
                                                              stage, damage, rebuilt):
    """A file of a finished stage deleted or cut short, or its whole folder gone, anywhere in the
    chain: the rerun says so, rebuilds that stage and those after it (and nothing before), and
    its report equals an uninterrupted run's."""
    output = tmp_path / "out"
    shutil.copytree(finished_output, output, symlinks=True)
    run_dir = output / dataset.name
    before = finished_stages(run_dir)
    [folder] = [run_dir / name for name in before if name.split("-")[0] == stage]
    damage(folder, run_dir)
    still_there = folder.is_dir()
    code, log = finish(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "rerun.txt")
    assert code == 0, log
    if still_there:
        assert f"{folder} is damaged" in log, log[-3000:]
    after = finished_stages(run_dir)
    assert set(after) == set(before), "the same folders, rebuilt in place"
    changed = {name.split("-")[0] for name in after if after[name] != before[name]}
    assert stage in changed
    if rebuilt is not None:
        assert changed == rebuilt
    report = json.loads((run_dir / "report.json").read_text())
    assert comparable(report) == comparable(reference)
    assert all(Path(run_dir / p).exists() for p in report["artefacts"].values() if isinstance(p, str))


def test_a_file_cut_short_in_any_stage_folder_leaves_the_chain_incomplete(dataset, finished_output, tmp_path):
    """Every stage folder of a finished run, blocks included: one of its files cut short makes the
    entry task's check of the chain fail (that stage and all after it rerun, as the cases above
    show end to end); put back, the chain is whole again. A block's file is one its stage links
    (a block's own table, which the stage combines into one of its own, is checked where the
    stage is rebuilt from its blocks)."""
    from tasks.base import STAGE_RECORD, folder_damage
    from workflow import FullPipeline
    output = tmp_path / "out"
    subprocess.run(["cp", "-a", str(finished_output), str(output)], check=True)   # hard links kept
    run_dir = output / dataset.name
    entry = dict(dataset=str(dataset), output=str(output), segmenter="gt", max_image_size=320)
    assert FullPipeline(**entry).complete()
    folders = sorted(p.parent for p in run_dir.glob("*-*/" + STAGE_RECORD))
    assert {f.name.split("-")[0] for f in folders} == set(STAGES) | set(BLOCKS)
    listed = {f.name: json.loads((f / STAGE_RECORD).read_text())["files"] for f in folders}
    for folder in folders:
        files = listed[folder.name]
        kind = folder.name.split("-")[0]
        if kind in BLOCKS:
            [stage_files] = [v for k, v in listed.items() if k.split("-")[0] == kind.removesuffix("_block")]
            files = {name: entry for name, entry in files.items() if name in stage_files}
        relative = max(files, key=lambda name: files[name][0])
        path = folder / relative
        data = path.read_bytes()
        path.write_bytes(data[:len(data) // 2])
        assert folder_damage(folder) == [f"{relative} is {len(data) // 2} bytes, not {len(data)}"]
        assert not FullPipeline(**entry).complete(), folder.name
        path.write_bytes(data)
        assert FullPipeline(**entry).complete(), folder.name


def test_verify_rereads_the_digests(dataset, finished_output, reference, tmp_path):
    """A file changed in place at its own size passes the cheap check; --verify finds it by its
    digest and rebuilds from that stage on."""
    output = tmp_path / "out"
    shutil.copytree(finished_output, output, symlinks=True)
    run_dir = output / dataset.name
    before = finished_stages(run_dir)
    [folder] = [run_dir / name for name in before if name.startswith("diffusion-")]
    ply = folder / "dense_labeled.ply"
    data = bytearray(ply.read_bytes())
    data[-100] ^= 0xFF
    ply.write_bytes(bytes(data))
    code, log = finish(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "plain.txt")
    assert code == 0 and finished_stages(run_dir) == before, "sizes and presence only: nothing rebuilt"
    code, log = finish(pipeline_args(dataset, output, "--local-scheduler", "--verify"), tmp_path / "verify.txt")
    assert code == 0, log
    assert f"{folder} is damaged (dense_labeled.ply has other contents" in log, log[-3000:]
    after = finished_stages(run_dir)
    assert {name.split("-")[0] for name in after if after[name] != before[name]} == {
        "diffusion", "geometry", "mesh", "evaluate", "report"}
    assert comparable(json.loads((run_dir / "report.json").read_text())) == comparable(reference)


def test_two_runs_at_once_on_one_output(dataset, reference, tmp_path):
    """Two runs 1.5 s apart into one output, sharing their first stages: both finish correctly,
    and each stage the two share is built once."""
    output = tmp_path / "out"
    first = start(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "a.txt")
    time.sleep(1.5)
    second = start(pipeline_args(dataset, output, "--local-scheduler", "--mask-dilation", "2",
                                 "--mask-classes", '["sky", "obstacle"]'), tmp_path / "b.txt")
    assert first.wait(300) == 0, (tmp_path / "a.txt").read_text()
    assert second.wait(300) == 0, (tmp_path / "b.txt").read_text()
    run_dir = output / dataset.name
    folders = {stage: sorted(p.name for p in run_dir.glob(f"{stage}-*")) for stage in STAGES}
    for stage in STAGES:
        expected = 2 if stage in ("mask", "mvs", "transfer", "diffusion", "geometry", "mesh", "evaluate", "report") else 1
        assert len(folders[stage]) == expected, folders
        assert all((run_dir / name / "stage.json").is_file() for name in folders[stage])
    # Evaluate's own reports: artefact paths relative to their folder, named by Evaluate's id
    # (the published one by the Report's, with its page's)
    local = lambda report: comparable({**report, "artefacts": None, "config_id": None, "page_id": None})
    reports = [json.loads((run_dir / name / "report.json").read_text()) for name in folders["evaluate"]]
    (same,) = [r for r in reports if local(r) == local(reference)]
    (masked,) = [r for r in reports if r is not same]
    assert masked["mvs"]["removed_by_mask_pct"] > reference["mvs"]["removed_by_mask_pct"]
    assert not list(run_dir.glob(".*.tmp-*"))


def test_the_same_command_twice_waits_and_both_succeed(dataset, reference, tmp_path):
    """A cron job started twice: the second waits for the first's stages instead of being refused
    by Luigi's lock, each stage is built once, and both exit 0 with the same report."""
    output = tmp_path / "out"
    first = start(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "a.txt")
    time.sleep(1.0)
    second = start(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "b.txt")
    assert first.wait(300) == 0, (tmp_path / "a.txt").read_text()
    assert second.wait(300) == 0, (tmp_path / "b.txt").read_text()
    run_dir = output / dataset.name
    assert all(len(list(run_dir.glob(f"{stage}-*"))) == 1 for stage in STAGES)
    assert "finished by another process" in (tmp_path / "b.txt").read_text() + (tmp_path / "a.txt").read_text()
    assert comparable(json.loads((run_dir / "report.json").read_text())) == comparable(reference)


def test_luigid_with_two_workers(dataset, reference, tmp_path, luigid):
    """The same pipeline under a real central scheduler on the loopback, two worker processes."""
    output = tmp_path / "out"
    code, log = finish(pipeline_args(dataset, output, "--scheduler-host", "127.0.0.1", "--scheduler-port",
                                     str(luigid), "--workers", "2"), tmp_path / "log.txt")
    assert code == 0, log
    assert "local-scheduler" not in log
    report = json.loads((output / dataset.name / "report.json").read_text())
    assert comparable(report) == comparable(reference)


@contextlib.contextmanager
def small_mount(path: Path, options: str):
    path.mkdir(parents=True, exist_ok=True)
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a small file system here ({result.stderr.decode().strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@pytest.mark.parametrize("options, words", [("size=600k", "the disk is full"), ("ro,size=1m", "read-only")])
def test_full_or_read_only_output_says_so_in_one_line(dataset, tmp_path, options, words):
    with small_mount(tmp_path / "mnt", options) as output:
        code, log = finish(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "log.txt")
        assert code != 0
        assert words in log and str(output) in log, log
        assert "Traceback" not in log, log
        assert not list(output.rglob(".*.tmp-*")), "a temporary folder was left behind"
    if "ro" not in options:  # with room again, the same command finishes
        code, log = finish(pipeline_args(dataset, tmp_path / "roomy", "--local-scheduler"), tmp_path / "again.txt")
        assert code == 0, log


@pytest.mark.parametrize("args, words", [
    (["--mask-classes", "notjson"], "--mask-classes 'notjson': cannot be read"),
    (["--max-image-size", "0"], "--max-image-size 0: must be positive"),
    (["--ratio-threshold", "2"], "--ratio-threshold 2.0: must lie in (0, 1]"),
    (["--semantic", "maybe"], "--semantic 'maybe': cannot be read"),
    (["--dataset", "", "--BuiltinScene-views", "1"], "--BuiltinScene-views 1: must be at least 2"),
])
def test_mistyped_parameter_is_one_line_before_any_work(dataset, tmp_path, args, words):
    output = tmp_path / "out"
    code, log = finish(pipeline_args(dataset, output, "--local-scheduler", *args), tmp_path / "log.txt")
    assert code != 0 and words in log, log
    assert "Traceback" not in log, log
    assert not output.exists(), "nothing was written"


def test_two_scene_generations_at_once(tmp_path):
    """Two processes rendering the same built-in scene into one output both succeed."""
    args = [LUIGI, "--module", "workflow", "BuiltinScene", "--output-root", str(tmp_path), "--views", "3",
            "--width", "96", "--height", "72", "--local-scheduler", "--no-lock"]  # two jobs, not one twice
    processes = [start(args, tmp_path / f"{i}.txt") for i in range(2)]
    for i, process in enumerate(processes):
        assert process.wait(120) == 0, (tmp_path / f"{i}.txt").read_text()
    scenes = list((tmp_path / "builtin").iterdir())
    assert [p.name for p in scenes if not p.name.startswith(".")] == ["synthetic-seed0-3views-96x72"]
    assert not list((tmp_path / "builtin").glob(".*.tmp-*"))


def test_exit_status_from_another_folder(tmp_path):
    """A cron job runs in its own folder: the project's luigi.cfg (defaults, exit codes) still holds."""
    args = [LUIGI, "--module", "workflow", "FullPipeline", "--dataset", str(tmp_path / "missing"),
            "--output", str(tmp_path / "out"), "--local-scheduler"]
    result = subprocess.run(args, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 30, result.stderr  # luigi.cfg [retcode] task_failed
    assert "does not exist" in result.stderr and "Traceback" not in result.stderr


def test_output_inside_the_dataset_folder(dataset, tmp_path):
    """The front door's key covers the files the stages read, not the output written beside them."""
    inner = tmp_path / "site"
    shutil.copytree(dataset, inner)
    code, log = finish(pipeline_args(inner, inner / "out", "--local-scheduler"), tmp_path / "log.txt", timeout=300)
    assert code == 0, log
    assert len(list((inner / "out" / "site" / ".checks").iterdir())) == 1


def test_luigi_cfg_values_are_checked_and_reach_every_task(dataset, tmp_path):
    """[pipeline] sets any parameter for every task (here MVS's, through FullPipeline); a bad
    value there is one line naming the section; an unknown key is a warning."""
    config = tmp_path / "night.cfg"
    config.write_text("[pipeline]\nmax_image_size = -5\nmvs_neighbour = 3\n")
    env = {**os.environ, "LUIGI_CONFIG_PATH": str(config)}
    result = subprocess.run(pipeline_args(dataset, tmp_path / "out", "--local-scheduler")[:6] + ["--local-scheduler"],
                            cwd=REPO_ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr
    assert "luigi.cfg [pipeline] max_image_size = -5: must be positive" in result.stderr
    assert "[pipeline] mvs_neighbour is not a parameter of any task" in result.stderr
    config.write_text("[pipeline]\nmvs_neighbours = 4\n")  # not the default (3)
    probe = ("import workflow; t = workflow.FullPipeline(); "
             "print(t.mvs_neighbours, t.stage_task().requires()['evaluate'].requires()['mvs'].mvs_neighbours)")
    result = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                            timeout=120, env=env)
    assert result.stdout.split() == ["4", "4"], result.stderr


def test_prune_removes_what_no_kept_report_needs(dataset, finished_output, tmp_path):
    """An older configuration's report and the MVS folder only it was built from are removed (its
    size said first by --dry-run), --keep-last 2 keeps them, a dataset a run holds is left alone,
    and the kept run reruns with nothing rebuilt."""
    import fcntl
    output = tmp_path / "out"
    shutil.copytree(finished_output, output, symlinks=True)
    run_dir = output / dataset.name
    before = finished_stages(run_dir)
    [sfm] = [name for name in before if name.startswith("sfm-")]
    old_mvs, old_report = run_dir / "mvs-0123456789ab", run_dir / "report-aaaaaaaaaaaa"
    old_mvs.mkdir()
    (old_mvs / "dense.ply").write_bytes(b"\0" * 3_000_000)
    (old_mvs / "stage.json").write_text(json.dumps({"files": {"dense.ply": [3_000_000, "x"]}, "upstream": {sfm: "y"},
                                                    "built": {"finished": 1.0}}))
    old_report.mkdir()
    (old_report / "stage.json").write_text(json.dumps({"files": {}, "upstream": {old_mvs.name: "z"},
                                                       "built": {"finished": 2.0}}))

    def prune(*extra):
        code, log = finish([LUIGI, "--module", "workflow", "Prune", "--output", str(output), "--local-scheduler",
                            *extra], tmp_path / "prune.txt")
        assert code == 0, log
        return log

    log = prune("--dry-run")
    assert "would remove 2 (3.0 MB)" in log and old_mvs.is_dir() and old_report.is_dir()
    prune("--keep-last", "2")
    assert old_mvs.is_dir() and old_report.is_dir()
    with open(run_dir / ".locks" / "run.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_SH)
        assert "a run is in progress" in prune() and old_mvs.is_dir()
    log = prune()
    assert "removing 2 (3.0 MB)" in log and not old_mvs.exists() and not old_report.exists()
    assert finished_stages(run_dir) == before
    code, log = finish(pipeline_args(dataset, output, "--local-scheduler"), tmp_path / "rerun.txt")
    assert code == 0, log
    assert finished_stages(run_dir) == before, "nothing the kept report needs was removed"
