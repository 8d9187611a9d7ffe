"""Per-image stages in blocks: the same folder as one block of every image, blocks that workers
share under a real luigid, and ids that follow the block's place."""
from __future__ import annotations

import luigi
import numpy as np

from data.io import read_table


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
    assert read_table(segments[1].dir / "segment.parquet").num_rows == 6
    assert not list(segments[1].dir.glob("stage.json.*"))
    # the stage's seconds are its blocks' work, not only the gathering
    from tasks.base import stage_record
    record = stage_record(features[1])
    assert record["seconds"] >= sum(b["seconds"] for b in _blocks(run_dir, "features"))
    assert record["summary"]["images"] == 6


def test_a_block_id_follows_its_place_and_the_stage(small_scene, tmp_path):
    from tasks.features import FeaturesBlock
    kwargs = {"dataset": str(small_scene), "output_root": str(tmp_path), "max_image_size": 320}
    ids = {FeaturesBlock(**kwargs, block_first=first, block_count=count).config_id()
           for first, count in ((0, 4), (4, 2), (0, 2))}
    assert len(ids) == 3
    assert (FeaturesBlock(**kwargs, block_first=0, block_count=4, max_features=500).config_id()
            != FeaturesBlock(**kwargs, block_first=0, block_count=4).config_id())


def test_two_workers_under_luigid_share_one_dataset(small_scene, tmp_path, monkeypatch, luigid):
    """Blocks of 2 images: two workers of a real luigid on the loopback build blocks of one stage
    at the same time, and the stages' folders are those of one worker."""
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
    assert len({b["built"]["pid"] for stage in ("features", "segment") for b in _blocks(run_dir, stage)}) > 1
    for name in ("view_000", "view_005"):
        np.testing.assert_array_equal(read_features(one[0].output().path, name)[1],
                                      read_features(two[0].output().path, name)[1])
