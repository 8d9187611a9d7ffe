"""Cache ids that follow contents, settings and code; stage folders that appear only when whole."""
from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from pathlib import Path

import numpy as np
import pytest

from data.io import write_png
from tasks import cache
from tasks.cache import build_folder, code_version, file_digest, tree_digest


def _dataset(root: Path, n: int = 3) -> Path:
    rng = np.random.default_rng(0)
    for i in range(n):
        write_png(root / "images" / f"{i:04d}.png", rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
    return root


def test_tree_digest_follows_names_and_contents(tmp_path):
    root = _dataset(tmp_path / "d")
    first = tree_digest(root / "images")
    assert tree_digest(root / "images") == first
    assert tree_digest(root / "missing") is None
    image = root / "images" / "0001.png"
    stat = image.stat()
    data = bytearray(image.read_bytes())
    data[-20] ^= 0xFF
    image.write_bytes(bytes(data))
    os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # same size and mtime: ctime still moves
    assert tree_digest(root / "images") != first
    image.rename(root / "images" / "0009.png")
    assert tree_digest(root / "images") not in (first, None)


def test_file_digest_cache_survives_the_process_and_misses_on_change(tmp_path):
    path = tmp_path / "f.bin"
    path.write_bytes(b"a" * 1000)
    cache_dir = tmp_path / "cache"
    digest = file_digest(path, cache_dir)
    assert len(list(cache_dir.iterdir())) == 1
    cache._memory.clear()  # as a new process would start
    assert file_digest(path, cache_dir) == digest
    path.write_bytes(b"b" * 1000)
    cache._memory.clear()
    assert file_digest(path, cache_dir) != digest


def test_code_version_covers_imported_project_modules():
    closure = cache._project_imports((cache.REPO_ROOT / "tasks" / "mvs" / "__init__.py").read_text())
    assert {"tasks.sfm", "tasks.base", "tasks.mvs.core"} <= closure
    assert code_version("tasks.mvs") != code_version("tasks.ingest")
    assert cache._module_file("data.io.write_png") is None  # a name, not a module


def _stage_tasks(tmp_path):
    from tasks.diffusion import LabelDiffusion
    from tasks.label_transfer import LabelTransfer
    from tasks.match import ConstrainedMatch
    from tasks.mvs import MVS
    dataset = _dataset(tmp_path / "ds")
    kwargs = {"dataset": str(dataset), "output_root": str(tmp_path / "out"), "segmenter": "gt"}
    return [ConstrainedMatch(**kwargs), MVS(**kwargs), LabelTransfer(**kwargs), LabelDiffusion(**kwargs)]


def _other_value(value):
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value + 1
    if isinstance(value, str):
        return value + "x"
    if isinstance(value, tuple):
        return tuple(_other_value(v) for v in value)
    raise TypeError(f"add a case for {type(value).__name__}")


def _changed_fields(settings, prefix=""):
    """(dotted field name, settings with that one leaf field changed), nested dataclasses included."""
    for field in dataclasses.fields(settings):
        value = getattr(settings, field.name)
        if dataclasses.is_dataclass(value):
            for name, inner in _changed_fields(value, f"{prefix}{field.name}."):
                yield name, dataclasses.replace(settings, **{field.name: inner})
        else:
            yield prefix + field.name, dataclasses.replace(settings, **{field.name: _other_value(value)})


def test_every_settings_field_reaches_the_id(tmp_path, monkeypatch):
    """A field added to a stage's settings dataclass (or to one nested in it, such as MVS's
    backend settings) changes that stage's id without more code."""
    for task in _stage_tasks(tmp_path):
        settings = task.settings()
        assert dataclasses.is_dataclass(settings)
        base_id = task.config_id()
        for name, changed in _changed_fields(settings):
            monkeypatch.setattr(type(task), "settings", lambda self, changed=changed: changed)
            assert task.config_id() != base_id, f"{type(settings).__name__}.{name} does not reach the id"
            monkeypatch.undo()


def test_stage_id_follows_code_version_and_dataset_contents(tmp_path, monkeypatch):
    from tasks.ingest import Ingest
    dataset = _dataset(tmp_path / "ds")
    task = Ingest(dataset=str(dataset), output_root=str(tmp_path / "out"))
    first = task.config_id()
    (dataset / "camera.txt").write_text("PINHOLE 32 24 30 30 16 12\n")
    with_camera = task.config_id()
    assert with_camera != first
    (dataset / "camera.txt").write_text("PINHOLE 32 24 31 31 16 12\n")
    assert task.config_id() not in (first, with_camera)
    monkeypatch.setattr("tasks.base.code_version", lambda module: "another")
    changed_code = task.config_id()
    monkeypatch.undo()
    assert changed_code != task.config_id()


def test_georeferencing_files_reach_sfm_and_what_follows_only(tmp_path):
    """gcp_list.txt and geo.txt are read by SfM: a change reruns SfM and every stage after it,
    not the stages before (the photos' own GPS is in Ingest's id with their bytes)."""
    from tasks.ingest import Ingest
    from tasks.mvs import MVS
    from tasks.segment import Segment
    from tasks.sfm import SfM
    dataset = _dataset(tmp_path / "ds")
    stages = {cls: cls(dataset=str(dataset), output_root=str(tmp_path / "out")) for cls in (Ingest, Segment, SfM, MVS)}
    ids = [{cls: task.config_id() for cls, task in stages.items()}]
    for name, text in (("gcp_list.txt", "EPSG:32633\n"), ("gcp_list.txt", "EPSG:32632\n"),
                       ("geo.txt", "EPSG:32633\nview_000.png 1 2 3\n")):
        (dataset / name).write_text(text)
        ids.append({cls: task.config_id() for cls, task in stages.items()})
    for before, after in zip(ids, ids[1:]):
        assert before[Ingest] == after[Ingest] and before[Segment] == after[Segment]
        assert before[SfM] != after[SfM] and before[MVS] != after[MVS]


def test_geo_txt_reaches_matching_only_where_the_pairing_reads_positions(tmp_path):
    """Spatial pairing (and auto above its exhaustive set size) pairs by the photos' positions:
    a geo.txt change reruns ConstrainedMatch there; exhaustive pairing, and auto on a set it
    matches whole, read no position, so matching stays as it is (SfM reruns either way)."""
    from tasks.match import ConstrainedMatch
    from tasks.pairing import PairingParams
    small, large = _dataset(tmp_path / "small"), _dataset(tmp_path / "large", PairingParams.exhaustive_max + 1)
    stages = {(root.name, pairing): ConstrainedMatch(dataset=str(root), output_root=str(tmp_path / "out"),
                                                     pairing=pairing)
              for root in (small, large) for pairing in ("spatial", "exhaustive", "auto")}
    before = {key: task.config_id() for key, task in stages.items()}
    for root in (small, large):
        (root / "geo.txt").write_text("EPSG:32633\n0000.png 1 2 3\n0001.png 4 5 6\n")
    changed = {key for key, task in stages.items() if task.config_id() != before[key]}
    assert changed == {("small", "spatial"), ("large", "spatial"), ("large", "auto")}


def test_moved_dataset_keeps_its_ids(tmp_path):
    from tasks.ingest import Ingest
    dataset = _dataset(tmp_path / "site")
    before = Ingest(dataset=str(dataset), output_root=str(tmp_path / "out")).config_id()
    moved = tmp_path / "elsewhere" / "site"
    moved.parent.mkdir()
    dataset.rename(moved)
    assert Ingest(dataset=str(moved), output_root=str(tmp_path / "out")).config_id() == before


def _done(path) -> bool:
    return (Path(path) / "done").is_file()


def _hold_build(target: str, seconds: float, started) -> None:
    with build_folder(Path(target), _done) as tmp:
        started.set()
        time.sleep(seconds)
        (tmp / "done").write_text("yes")


def _builder_in_another_process(target: Path, seconds: float) -> multiprocessing.Process:
    """A process that holds target's build for `seconds`, returned once it has started."""
    started = multiprocessing.Event()
    holder = multiprocessing.Process(target=_hold_build, args=(str(target), seconds, started))
    holder.start()
    assert started.wait(10)
    return holder


def test_second_builder_waits_and_takes_the_finished_folder(tmp_path):
    target = tmp_path / "stage-abc"
    holder = _builder_in_another_process(target, 1.0)
    assert not target.exists(), "not visible while being built"
    with build_folder(target, _done) as tmp:
        assert tmp is None, "the other process finished it while this one waited"
    holder.join(10)
    assert _done(target)


def test_folder_left_by_a_killed_builder_is_swept(tmp_path):
    target = tmp_path / "stage-abc"
    holder = _builder_in_another_process(target, 30)
    holder.kill()
    holder.join(10)
    assert len(list(tmp_path.glob(".stage-abc.tmp-*"))) == 1 and not target.exists()
    with build_folder(target, _done) as tmp:
        (tmp / "done").write_text("yes")
    assert _done(target) and not list(tmp_path.glob(".stage-abc.tmp-*"))


def test_failed_build_leaves_nothing(tmp_path):
    target = tmp_path / "stage-abc"
    with pytest.raises(RuntimeError):
        with build_folder(target, lambda p: False) as tmp:
            (tmp / "half").write_text("x")
            raise RuntimeError("stage failed")
    assert not target.exists() and not list(tmp_path.glob(".stage-abc.tmp-*"))


def test_incomplete_stage_folder_is_not_done_and_is_replaced(tmp_path):
    """A folder without stage.json (say, from an older version's race) is rebuilt, not trusted."""
    from tasks.base import StageTarget, is_stage_folder
    target = tmp_path / "segment-abc"
    (target / "labels").mkdir(parents=True)
    assert not StageTarget(str(target)).exists()
    with build_folder(target, is_stage_folder) as tmp:
        (tmp / "stage.json").write_text('{"files": {}}')
    assert is_stage_folder(target) and not (target / "labels").exists()


def test_every_parameter_a_stage_reads_reaches_its_id(tmp_path):
    """A stage hashes its own parameters and the upstream ones it declares it reads; any other
    `self.<parameter>` in its source would be a read that its id does not see."""
    import inspect
    import re

    from tasks import registry
    from workflow import Comparison, Evaluate
    for cls in (*registry.PIPELINE_STAGES, Evaluate, Comparison):
        task = cls(dataset=str(tmp_path), output_root=str(tmp_path / "out"))
        reads = set(re.findall(r"self\.([a-z_]+)\b", inspect.getsource(cls))) & set(task.get_param_names())
        missing = reads - task.hashed_param_names() - {"dataset", "output_root"}
        assert not missing, f"{cls.__name__} reads {sorted(missing)} without hashing them"


def test_baseline_ignores_mask_classes(tmp_path):
    from tasks.mvs import MVS
    dataset = _dataset(tmp_path / "ds")
    ids = {MVS(dataset=str(dataset), output_root=str(tmp_path / "out"), semantic=False, mask_classes=classes).config_id()
           for classes in (["sky"], ["sky", "obstacle"])}
    assert len(ids) == 1, "--semantic false masks nothing: the mask classes change no result"
    assert len({MVS(dataset=str(dataset), output_root=str(tmp_path / "out"), mask_classes=classes).config_id()
                for classes in (["sky"], ["sky", "obstacle"])}) == 2
