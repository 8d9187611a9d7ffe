"""Per-image stages in blocks: the same folder as one block of every image, blocks that workers
share under a real luigid, and ids that follow the block's place."""
from __future__ import annotations

from pathlib import Path

import luigi
import numpy as np
import pytest

from data.io import read_table

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

REPO_ROOT = Path(__file__).resolve().parents[1]


def _stages(dataset, output):
    from tasks.features import Features
    from tasks.segment import Segment
    kwargs = {"dataset": str(dataset), "output_root": str(output), "max_image_size": 320}
    return Features(**kwargs), Segment(**kwargs, segmenter="gt")


def _blocks(run_dir, stage):
    from data.io import read_json
    return sorted((read_json(p / "stage.json") for p in run_dir.glob(f"{stage}_block-*")),
                  key=lambda record: record["params"]["block"])


def test_blocks_gather_into_what_one_block_writes(small_scene, tmp_path, monkeypatch):
    import tasks.blocks
    from tasks.features import read_features
    from tasks.segment import SegmentedImages
    monkeypatch.setattr(tasks.blocks, "BLOCK_IMAGES", 100)
    whole = _stages(small_scene, tmp_path / "whole")
    assert luigi.build(list(whole), local_scheduler=True, workers=1, log_level="WARNING")
    monkeypatch.setattr(tasks.blocks, "BLOCK_IMAGES", 4)
    blocked = _stages(small_scene, tmp_path / "blocked")
    assert luigi.build(list(blocked), local_scheduler=True, workers=1, log_level="WARNING")
    run_dir = blocked[0].run_dir()
    for stage in ("features", "segment"):
        assert [b["params"]["block"] for b in _blocks(run_dir, stage)] == [[0, 4], [4, 2]]
    features = [stage.output().path for stage in (whole[0], blocked[0])]
    segments = [SegmentedImages(stage.output().path) for stage in (whole[1], blocked[1])]
    names = segments[0].names
    assert len(names) == 6 and segments[1].names == names
    for name in names:
        (kp_a, desc_a), (kp_b, desc_b) = (read_features(f, name) for f in features)
        np.testing.assert_array_equal(kp_a, kp_b)
        np.testing.assert_array_equal(desc_a, desc_b)
        np.testing.assert_array_equal(segments[0].labels(name), segments[1].labels(name))
    # the stage's own table combines the blocks' (not a link to one), its label maps are theirs
    assert read_table(segments[1].dir / "segment.parquet").num_rows == 6
    block_dirs = [run_dir / f"segment_block-{b['config_id']}" for b in _blocks(run_dir, "segment")]
    assert (segments[1].dir / "segment.parquet").stat().st_ino not in {
        (d / "segment.parquet").stat().st_ino for d in block_dirs}
    assert (segments[1].labels_dir / "view_005.png").stat().st_ino == (
        block_dirs[1] / "labels" / "view_005.png").stat().st_ino
    # its seconds are its blocks' work once, and its own linking
    from tasks.base import stage_record
    record = stage_record(features[1])
    block_seconds = sum(b["seconds"] for b in _blocks(run_dir, "features"))
    assert record["seconds"] == pytest.approx(block_seconds + record["wall_seconds"])
    assert record["wall_seconds"] < block_seconds and record["summary"]["images"] == 6


def _without_seconds(value):
    if isinstance(value, dict):
        return {k: _without_seconds(v) for k, v in value.items() if "seconds" not in k}
    return value


def test_depth_maps_in_blocks_fuse_into_the_cloud_of_one_block(small_scene, tmp_path, monkeypatch):
    """MVS's depth maps in blocks of registered views, fused from their files: the very cloud
    and statistics of one block of every view."""
    import tasks.blocks
    from tasks.mvs import MVS, DenseResult
    kwargs = {"dataset": str(small_scene), "max_image_size": 320, "segmenter": "gt"}
    runs = {}
    for size in (100, 4):
        monkeypatch.setattr(tasks.blocks, "BLOCK_IMAGES", size)
        runs[size] = MVS(**kwargs, output_root=str(tmp_path / str(size)))
        assert luigi.build([runs[size]], local_scheduler=True, workers=1, log_level="WARNING")
    whole, blocked = (DenseResult(Path(runs[size].output().path)) for size in (100, 4))
    assert [b["params"]["block"] for b in _blocks(runs[4].run_dir(), "mvs")] == [[0, 4], [4, 2]]
    assert blocked.ply_path.read_bytes() == whole.ply_path.read_bytes()
    assert _without_seconds(blocked.stats()) == _without_seconds(whole.stats())
    assert blocked.stats()["dense_points"] > 10_000
    name = runs[4].block_names()[5]  # in the second block
    (block_dir,) = [runs[4].run_dir() / f"mvs_block-{b['config_id']}" for b in _blocks(runs[4].run_dir(), "mvs")
                    if b["params"]["block"] == [4, 2]]
    assert (blocked.dir / "depth_maps" / f"{name}.npz").stat().st_ino == (
        block_dir / "depth_maps" / f"{name}.npz").stat().st_ino
    np.testing.assert_array_equal(blocked.depth_map(name)["depth"], whole.depth_map(name)["depth"])


def test_block_files_are_copied_where_links_cannot_be_made(tmp_path, monkeypatch):
    import errno
    import os

    from tasks.blocks import link_block_files
    block = tmp_path / "block"
    (block / "labels").mkdir(parents=True)
    (block / "labels" / "a.png").write_bytes(b"a")
    (block / "table.parquet").write_bytes(b"t")
    with pytest.raises(RuntimeError, match="not whole"):
        link_block_files(block, tmp_path / "out", ("table.parquet",))
    (block / "stage.json").write_text('{"files": {"labels/a.png": [1, "-"], "table.parquet": [1, "-"]}}')

    def no_links(source, target):
        raise OSError(errno.EXDEV, "cross-device link")
    monkeypatch.setattr(os, "link", no_links)
    link_block_files(block, tmp_path / "out", ("table.parquet",))
    assert (tmp_path / "out" / "labels" / "a.png").read_bytes() == b"a"
    assert not (tmp_path / "out" / "table.parquet").exists() and not (tmp_path / "out" / "stage.json").exists()
    monkeypatch.undo()
    with pytest.raises(FileExistsError):  # two blocks writing one file: a bug, never an overwrite
        link_block_files(block, tmp_path / "out", ("table.parquet",))


def test_a_block_id_follows_its_place_and_the_stage(small_scene, tmp_path):
    from tasks.features import FeaturesBlock
    kwargs = {"dataset": str(small_scene), "output_root": str(tmp_path), "max_image_size": 320}
    ids = {FeaturesBlock(**kwargs, block_first=first, block_count=count).config_id()
           for first, count in ((0, 4), (4, 2), (0, 2))}
    assert len(ids) == 3
    assert (FeaturesBlock(**kwargs, block_first=0, block_count=4, max_features=500).config_id()
            != FeaturesBlock(**kwargs, block_first=0, block_count=4).config_id())


def test_two_workers_under_luigid_share_one_dataset(small_scene, tmp_path, monkeypatch, luigid):
    """Blocks of 2 images: the two worker processes of one run under a real luigid on the loopback
    build blocks at the same time, and the stages' folders are those of one worker."""
    import tasks.blocks
    from tasks.features import read_features
    monkeypatch.setattr(tasks.blocks, "BLOCK_IMAGES", 2)
    one = _stages(small_scene, tmp_path / "one")
    assert luigi.build(list(one), local_scheduler=True, workers=1, log_level="WARNING")
    two = _stages(small_scene, tmp_path / "two")
    assert luigi.build(list(two), scheduler_host="127.0.0.1", scheduler_port=luigid, workers=2, log_level="WARNING")
    run_dir = two[0].run_dir()
    spans = [(b["built"]["started"], b["built"]["finished"]) for stage in ("features", "segment")
             for b in _blocks(run_dir, stage)]
    assert len(spans) == 6
    overlapping = sum(a0 < b1 and b0 < a1 for i, (a0, a1) in enumerate(spans) for b0, b1 in spans[i + 1:])
    assert overlapping >= 1, f"no two blocks ran at once: {spans}"
    for name in ("view_000", "view_005"):
        np.testing.assert_array_equal(read_features(one[0].output().path, name)[1],
                                      read_features(two[0].output().path, name)[1])


def _wait_for_a_worker(port: int, process, timeout: float = 120.0) -> None:
    """Until the scheduler on `port` knows a worker (the assistant asking it for work)."""
    import json
    import time
    import urllib.request
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert process.poll() is None, f"the assistant exited with {process.returncode}"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/worker_list") as answer:
            if json.load(answer)["response"]:
                return
        time.sleep(0.2)
    raise AssertionError(f"no worker reached the scheduler within {timeout} s")


def test_an_assistant_in_another_process_takes_blocks(small_scene, tmp_path, monkeypatch, luigid):
    """A second machine joins as a Luigi assistant (`--assistant`): a worker in another process,
    which registered none of these tasks, builds some of the blocks."""
    import os
    import subprocess
    import sys

    import time

    import tasks.blocks
    monkeypatch.setattr(tasks.blocks, "BLOCK_IMAGES", 1)
    # this process's blocks slowed down (a slower first machine), so that the assistant, asking for
    # work every 0.1 s, is sure to find some pending, however fast a block is here
    build = tasks.blocks.ImageBlock.build
    monkeypatch.setattr(tasks.blocks.ImageBlock, "build", lambda self, out_dir: (time.sleep(1.0), build(self, out_dir))[1])
    assistant = subprocess.Popen(
        [sys.executable, "-c", "import luigi, workflow, tasks.blocks as blocks; blocks.BLOCK_IMAGES = 1; "
         "luigi.configuration.get_config().set('worker', 'keep_alive', 'true'); "
         "luigi.configuration.get_config().set('worker', 'wait_interval', '0.1'); "
         f"luigi.build([], assistant=True, scheduler_host='127.0.0.1', scheduler_port={luigid}, workers=1, "
         "log_level='WARNING')"], cwd=REPO_ROOT, start_new_session=True)
    try:
        _wait_for_a_worker(luigid, assistant)  # else a quick run can be over before it has started
        stages = _stages(small_scene, tmp_path / "out")
        assert luigi.build(list(stages), scheduler_host="127.0.0.1", scheduler_port=luigid, workers=1,
                           log_level="WARNING")
    finally:
        os.killpg(assistant.pid, 15)
        assistant.wait(30)
    builders = {b["built"]["pid"] for stage in ("features", "segment") for b in _blocks(stages[0].run_dir(), stage)}
    assert assistant.pid in builders, f"the assistant built no block: {builders}"
