"""The front door: bad photos, label maps, calibrations and parameters are named before any stage
runs; ground truth used only for scoring never stops a run; results of two datasets never mix."""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import luigi
import numpy as np
import pytest

from data.cameras import parse_camera_line
from data.dataset import Dataset
from data.io import InputError, image_file_problem, read_json, read_label_map, write_png
from tasks.base import RunDirTaken, claim_run_dir
from tasks.check_inputs import check_dataset
from tasks.params import ParameterError

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

PHOTO = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)


def run(task) -> bool:
    return luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")


def jpeg(**flags) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] + [v for pair in flags.items() for v in (getattr(cv2, pair[0]), pair[1])]
    return cv2.imencode(".jpg", PHOTO, params)[1].tobytes()


def test_image_check_finds_cut_off_files(tmp_path):
    cases = {"good.jpg": jpeg(), "progressive.jpg": jpeg(IMWRITE_JPEG_PROGRESSIVE=1),
             "trailer.jpg": jpeg() + b"phone maker's trailer", "good.png": cv2.imencode(".png", PHOTO)[1].tobytes()}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        assert image_file_problem(tmp_path / name) is None, name
    for name, data in (("cut.jpg", jpeg()), ("cut_progressive.jpg", jpeg(IMWRITE_JPEG_PROGRESSIVE=1)),
                       ("cut.png", cv2.imencode(".png", PHOTO)[1].tobytes())):
        (tmp_path / name).write_bytes(data[:len(data) * 2 // 3])
        assert "truncated" in image_file_problem(tmp_path / name), name
    assert cv2.imread(str(tmp_path / "cut.jpg")) is not None, "OpenCV alone would take the grey-filled copy"


def test_image_check_passes_real_photos(shared_dir):
    for path in sorted((shared_dir / "datasets" / "herzjesu-p8" / "images").iterdir())[:3]:
        assert image_file_problem(path) is None, path


def test_label_values_are_checked_when_read(tmp_path):
    labels = np.ones((8, 8), np.uint8)
    labels[2, 3] = 200
    write_png(tmp_path / "bad.png", labels)
    with pytest.raises(InputError, match=r"bad.png holds values \[200\]"):
        read_label_map(tmp_path / "bad.png", num_classes=8)
    wide = np.ones((8, 8), np.uint16)
    wide[0, 0] = 257  # would become 1 (building) if cast to 8 bits
    cv2.imwrite(str(tmp_path / "wide.png"), wide)
    with pytest.raises(InputError, match=r"wide.png holds values \[257\]"):
        read_label_map(tmp_path / "wide.png", num_classes=8)
    cv2.imwrite(str(tmp_path / "wide_ok.png"), np.full((8, 8), 3, np.uint16))
    assert read_label_map(tmp_path / "wide_ok.png", num_classes=8).dtype == np.uint8


@pytest.mark.parametrize("line, message", [
    ("PINHOLE 100 80 -50 50 50 40", "focal length"),
    ("PINHOLE 100 80 50 50 150 40", "principal point"),
    ("PINHOLE 100 80 50 50 50", "takes 4 params"),
])
def test_camera_txt_is_checked(line, message):
    with pytest.raises(InputError, match=message):
        parse_camera_line(line, "camera.txt")


def _copy(scene: Path, to: Path) -> Path:
    shutil.copytree(scene, to)
    return to


def test_check_dataset_names_every_problem(small_scene, tmp_path):
    dataset = _copy(small_scene, tmp_path / "site")
    assert check_dataset(Dataset(dataset), "gt") == ([], [])
    good = (dataset / "images" / "view_001.png").read_bytes()
    (dataset / "images" / "view_001.png").write_bytes(good[:len(good) // 2])
    (dataset / "camera.txt").write_text("PINHOLE 320 240 -300 300 160 120\n")
    labels = cv2.imread(str(dataset / "labels" / "view_002.png"), cv2.IMREAD_UNCHANGED)
    labels[0, 0] = 200
    write_png(dataset / "labels" / "view_002.png", labels)
    problems, _ = check_dataset(Dataset(dataset), "gt")
    text = "\n".join(problems)
    assert len(problems) == 3
    assert "view_001.png" in text and "truncated" in text
    assert "camera.txt" in text and "focal length" in text
    assert "view_002.png holds values [200]" in text


def test_spatial_pairing_needs_photos_with_positions(small_scene, tmp_path):
    """--pairing spatial on photos without GPS is refused before any stage, naming the flag and
    what to do; with a geo.txt giving two positions it passes."""
    dataset = _copy(small_scene, tmp_path / "site")
    problems, _ = check_dataset(Dataset(dataset), "gt", pairing="spatial")
    assert len(problems) == 1 and "--pairing spatial: 0 photo(s)" in problems[0] and "--pairing retrieval" in problems[0]
    from tasks.match import ConstrainedMatch
    stage = ConstrainedMatch(dataset=str(dataset), output_root=str(tmp_path / "out"), pairing="spatial")
    names = Dataset(dataset).image_names
    with pytest.raises(InputError, match=r"--pairing spatial: 0 photo\(s\) of the 6 carry a position"):
        stage.positions(names)  # the stage says the same where the front door does not run (the built-in scene)
    (dataset / "geo.txt").write_text("EPSG:32633\nview_000.png 500000 5000000 10\nview_001.png 500004 5000000 10\n")
    assert check_dataset(Dataset(dataset), "gt", pairing="spatial")[0] == []
    assert sorted(stage.positions(names)) == ["view_000", "view_001"]


def test_labels_only_for_scoring_are_warnings(small_scene, tmp_path):
    dataset = _copy(small_scene, tmp_path / "site")
    write_png(dataset / "labels" / "view_002.png", np.full((10, 10), 9, np.uint8))
    problems, warnings = check_dataset(Dataset(dataset), "facade-deeplab")
    assert problems == []
    assert any("view_002.png" in w and "left out of the segmentation scores" in w for w in warnings)


def test_one_image_and_a_bare_onnx_are_refused(small_scene, tmp_path):
    dataset = tmp_path / "one"
    (dataset / "images").mkdir(parents=True)
    shutil.copy(small_scene / "images" / "view_000.png", dataset / "images")
    problems, _ = check_dataset(Dataset(dataset), "models/facade-deeplab.onnx")
    assert any("at least 2" in p for p in problems)
    assert any("pass the model's .json config" in p for p in problems)


@pytest.mark.parametrize("kwargs, flag", [
    ({"max_image_size": 0}, "--max-image-size"), ({"max_image_size": -5}, "--max-image-size"),
    ({"ratio_threshold": 2.0}, "--ratio-threshold"), ({"ratio_threshold": 0.0}, "--ratio-threshold"),
    ({"mask_classes": ["skyy"]}, "--mask-classes"), ({"mask_dilation": -1}, "--mask-dilation"),
    ({"mvs_neighbours": 0}, "--mvs-neighbours"), ({"depth_tolerance": -0.1}, "--depth-tolerance"),
    ({"splat_radius": -1}, "--splat-radius"), ({"pairing_window": 0}, "--pairing-window"),
    ({"pairing_neighbours": 0}, "--pairing-neighbours"), ({"mesh_depth": 40}, "--mesh-depth"),
    ({"mesh_depth": 4}, "--mesh-depth"),
    ({"diffusion_neighbours": 0}, "--diffusion-neighbours"), ({"diffusion_iterations": -1}, "--diffusion-iterations"),
    ({"diffusion_anchor": -0.5}, "--diffusion-anchor"), ({"diffusion_sure_margin": -1.0}, "--diffusion-sure-margin"),
])
def test_bad_parameters_stop_the_task_before_it_exists(kwargs, flag):
    from workflow import FullPipeline
    with pytest.raises(ParameterError, match=f"^{flag} .*e.g. {flag} "):
        FullPipeline(**kwargs)


def test_unparsable_parameter_names_itself():
    from tasks.mask import Mask
    with pytest.raises(ParameterError, match=r"--mask-classes 'notjson': cannot be read .*e\.g\."):
        Mask.mask_classes.parse("notjson")
    from tasks.geometry import LabelGeometry
    with pytest.raises(ParameterError, match=r"--label-geometry 'maybe': cannot be read .*e\.g\. --label-geometry false"):
        LabelGeometry.label_geometry.parse("maybe")


def test_bad_input_fails_before_any_stage(small_scene, tmp_path):
    from workflow import FullPipeline
    dataset = _copy(small_scene, tmp_path / "site")
    (dataset / "camera.txt").write_text("PINHOLE 320 240 300 300 400 120\n")
    output = tmp_path / "out"
    assert not run(FullPipeline(dataset=str(dataset), output=str(output), segmenter="gt", max_image_size=320))
    failure = read_json(output / "site" / "failure.json")
    assert failure["stage"] == "inputs" and "principal point" in failure["error"]
    assert not [p for p in (output / "site").iterdir() if not p.name.startswith(".") and p.is_dir()]


def test_changed_dataset_reruns_in_the_same_process(small_scene, tmp_path):
    """Photos added after a run (the advice SfM gives) are taken by the next run, and only the
    stages that read them, directly or not, run again."""
    from workflow import FullPipeline
    dataset = _copy(small_scene, tmp_path / "site")
    held_back = tmp_path / "later"
    held_back.mkdir()
    for name in ("view_004.png", "view_005.png"):
        shutil.move(dataset / "images" / name, held_back / name)
    output = tmp_path / "out"
    task = FullPipeline(dataset=str(dataset), output=str(output), segmenter="gt", max_image_size=320)
    assert run(task)
    assert read_json(output / "site" / "report.json")["sfm"]["images"] == 4
    for name in ("view_004.png", "view_005.png"):
        shutil.move(held_back / name, dataset / "images" / name)
    assert not task.complete()
    assert run(FullPipeline(dataset=str(dataset), output=str(output), segmenter="gt", max_image_size=320))
    report = read_json(output / "site" / "report.json")
    assert report["sfm"]["images"] == 6 and report["dataset_path"] == str(dataset.resolve())
    assert len(list((output / "site").glob("ingest-*"))) == 2


@pytest.mark.parametrize("task", ["Segment", "SfM", "FullPipeline"])
def test_an_unknown_model_stops_any_task_that_takes_it_before_it_exists(small_scene, tmp_path, task):
    """A stage run on its own has no front door: the model's config is checked with the
    parameter, so an unknown --segmenter is one line and nothing runs (it was a traceback from
    Luigi's scheduling, or a failure once Ingest and Features had run)."""
    import workflow
    where = {"output": str(tmp_path / "out")} if task == "FullPipeline" else {"output_root": str(tmp_path / "out")}
    with pytest.raises(ParameterError, match="^--segmenter 'nosuch': no model config .*e.g. --segmenter "):
        getattr(workflow, task)(dataset=str(small_scene), segmenter="nosuch", **where)
    assert not (tmp_path / "out").exists()


def test_bad_scoring_labels_still_land_the_reconstruction(small_scene, tmp_path):
    from workflow import FullPipeline
    dataset = _copy(small_scene, tmp_path / "site")
    write_png(dataset / "labels" / "view_003.png", np.full((240, 320), 200, np.uint8))
    output = tmp_path / "out"
    assert run(FullPipeline(dataset=str(dataset), output=str(output), segmenter="facade-deeplab", max_image_size=320))
    report = read_json(output / "site" / "report.json")
    assert any("view_003.png" in w for w in report["warnings"])
    assert report["segmentation"]["accuracy"] is not None, "scored on the sound label maps"
    assert report["sfm"]["registered"] >= 5


def test_same_named_datasets_do_not_share_results(small_scene, tmp_path):
    from workflow import FullPipeline
    first = _copy(small_scene, tmp_path / "a" / "site")
    second = _copy(small_scene, tmp_path / "b" / "site")
    output = tmp_path / "out"
    assert run(FullPipeline(dataset=str(first), output=str(output), segmenter="gt", max_image_size=320))
    report_before = (output / "site" / "report.json").read_text()
    assert not run(FullPipeline(dataset=str(second), output=str(output), segmenter="gt", max_image_size=320))
    assert (output / "site" / "report.json").read_text() == report_before
    assert not (output / "site" / "failure.json").exists(), "nothing written into the other dataset's folder"
    with pytest.raises(RunDirTaken) as refused:
        claim_run_dir(output / "site", second.resolve())
    assert str(first.resolve()) in str(refused.value) and str(second.resolve()) in str(refused.value)
    assert "--output" in str(refused.value)
    shutil.rmtree(first)  # the first dataset is gone (moved or deleted): the second may take the name
    assert run(FullPipeline(dataset=str(second), output=str(output), segmenter="gt", max_image_size=320))
    assert read_json(output / "site" / "report.json")["dataset_path"] == str(second.resolve())


def test_batch_takes_pipeline_parameters_and_any_letter_case(small_scene, tmp_path):
    from workflow import BatchPipeline
    survey = tmp_path / "survey"
    shutil.copytree(small_scene, survey / "upper")
    (survey / "upper" / "images").rename(survey / "upper" / "Images")
    (survey / "loose").mkdir()
    shutil.copy(small_scene / "images" / "view_000.png", survey / "loose")
    (survey / "notes").mkdir()
    output = tmp_path / "out"
    assert not run(BatchPipeline(survey_root=str(survey), output=str(output), segmenter="gt", max_image_size=320))
    rows = {row["name"]: row for row in read_json(output / "summary.json")["datasets"]}
    assert set(rows) == {"upper", "loose"}
    assert rows["upper"]["status"] == "ok", rows["upper"]["error"]
    assert rows["loose"]["status"] == "failed" and "no images/ folder" in rows["loose"]["error"]
    report = read_json(output / rows["upper"]["report"])
    assert report["segmenter"] == "gt" and report["segmentation"]["accuracy"] == pytest.approx(1.0)


def test_front_door_knows_sizes_to_the_pixel_and_the_calibration(small_scene, tmp_path):
    dataset = _copy(small_scene, tmp_path / "site")
    labels = cv2.imread(str(dataset / "labels" / "view_001.png"), cv2.IMREAD_UNCHANGED)
    write_png(dataset / "labels" / "view_001.png", labels[:, :315])
    (dataset / "camera.txt").write_text("\ufeffPINHOLE 3072 2048 2760 2760 1536 1024\n")
    problems, _ = check_dataset(Dataset(dataset), "gt")
    assert any("view_001.png is 315x240" in p for p in problems), problems
    assert any("camera.txt is for 3072x2048 images but 6 of 6 photos" in p for p in problems), problems
    (dataset / "camera.txt").write_bytes(b"PINHOLE \xff\xfe 320 240\n")
    assert any("write it as plain text" in p for p in check_dataset(Dataset(dataset), "gt")[0])


def test_digests_follow_symlinks_and_ignore_stray_files(small_scene, tmp_path):
    from tasks.ingest import Ingest
    from workflow import Evaluate
    dataset = _copy(small_scene, tmp_path / "site")
    elsewhere = tmp_path / "gt_elsewhere"
    shutil.move(dataset / "gt", elsewhere)
    (dataset / "gt").symlink_to(elsewhere)
    evaluate = Evaluate(dataset=str(dataset), output_root=str(tmp_path / "out"), segmenter="gt")
    before = evaluate.config_id()
    images = (elsewhere / "sparse" / "images.txt").read_text()
    (elsewhere / "sparse" / "images.txt").write_text(images.replace("0.0", "0.1", 1))
    assert evaluate.config_id() != before, "a changed file behind a symlink reruns Evaluate"
    ingest = Ingest(dataset=str(dataset), output_root=str(tmp_path / "out"))
    ingest_id = ingest.config_id()
    (dataset / "images" / ".DS_Store").write_bytes(b"finder")
    (dataset / "images" / "notes.txt").write_text("shot on a cloudy day")
    assert ingest.config_id() == ingest_id, "files that are not photos do not rerun anything"


def test_scoring_a_segmenter_needs_labels(small_scene, tmp_path):
    dataset = _copy(small_scene, tmp_path / "site")
    shutil.rmtree(dataset / "labels")
    assert check_dataset(Dataset(dataset), "facade-deeplab")[0] == []
    problems, _ = check_dataset(Dataset(dataset), "facade-deeplab", needs_labels=True)
    assert any("scoring a segmenter needs ground-truth label maps" in p for p in problems), problems


@pytest.mark.parametrize("text", ['{"bbox_min": "x", "bbox_max": [1, 2, 3]}', "[1]", "", '{"bbox_min": [0, 0], "bbox_max": [1, 1]}'])
def test_damaged_scene_json_is_a_warning(small_scene, tmp_path, text):
    from scoring.truth import GroundTruth
    dataset = _copy(small_scene, tmp_path / "site")
    (dataset / "gt" / "scene.json").write_text(text)
    warnings: list[str] = []
    truth = GroundTruth(Dataset(dataset), warnings)
    assert truth.scene == {} and any("scene.json" in w for w in warnings)
    assert truth.taus(), "the object's size still comes from the points"


def test_damaged_cache_files_are_misses(tmp_path):
    from tasks import cache
    from tasks.builtin_scene import BuiltinScene
    (tmp_path / "f").write_bytes(b"abc")
    digest = cache.file_digest(tmp_path / "f", tmp_path / "digests")
    for damaged in ('{"no": "key"}', "[1, 2]", "not json"):
        cache._memory.clear()
        for entry in (tmp_path / "digests").iterdir():
            entry.write_text(damaged)
        assert cache.file_digest(tmp_path / "f", tmp_path / "digests") == digest
    scene = BuiltinScene(output_root=str(tmp_path / "out"))
    scene.dataset_root().mkdir(parents=True)
    for damaged in ("garbage", "[]"):
        (scene.dataset_root() / ".builtin_scene.json").write_text(damaged)
        assert not scene.complete(), "a damaged marker renders the scene again"


def test_photo_folder_oddities_are_named_or_skipped(small_scene, tmp_path):
    """A dangling link is named, not dropped; every stem shared is listed; macOS's `._` files are
    skipped with a warning; an empty photo is called empty; label maps match in any letter case,
    and one without a photo is a warning."""
    dataset = _copy(small_scene, tmp_path / "site")
    images, labels = dataset / "images", dataset / "labels"
    (images / "lost.jpg").symlink_to(tmp_path / "nowhere.jpg")
    problems, _ = check_dataset(Dataset(dataset), "gt")
    assert len(problems) == 1 and "lost.jpg" in problems[0] and "symbolic link" in problems[0]
    (images / "lost.jpg").unlink()
    shutil.copyfile(images / "view_001.png", images / "view_001.jpg")
    shutil.copyfile(images / "view_002.png", images / "view_002.tif")
    problems, _ = check_dataset(Dataset(dataset), "gt")
    assert len(problems) == 1 and "view_001.jpg and view_001.png" in problems[0] \
        and "view_002.png and view_002.tif" in problems[0]
    (images / "view_001.jpg").unlink()
    (images / "view_002.tif").unlink()
    (images / "._view_001.png").write_bytes(b"\x00\x05\x16\x07AppleDouble")
    (labels / "view_003.png").rename(labels / "view_003.PNG")
    (labels / "extra.png").write_bytes((labels / "view_004.png").read_bytes())
    problems, warnings = check_dataset(Dataset(dataset), "gt")
    assert problems == []
    assert any("._view_001.png" in w and "skipped" in w for w in warnings)
    assert any("extra.png" in w and "no photo" in w for w in warnings)
    assert Dataset(dataset).label_path("view_003").name == "view_003.PNG"
    (images / "view_005.png").write_bytes(b"")
    problems, _ = check_dataset(Dataset(dataset), "gt")
    assert len(problems) == 1 and "view_005.png" in problems[0] and "empty (0 bytes)" in problems[0]


def test_an_output_that_is_a_file_is_refused_in_one_line(tmp_path):
    from workflow import FullPipeline
    (tmp_path / "results").write_text("not a folder")
    with pytest.raises(ParameterError, match="^--output .*results.*is a file, not a folder"):
        FullPipeline(output=str(tmp_path / "results"))


def test_a_missing_dataset_leaves_no_results_folder(tmp_path):
    from workflow import FullPipeline
    output = tmp_path / "out"
    assert not run(FullPipeline(dataset=str(tmp_path / "no-such-site"), output=str(output)))
    assert not (output / "no-such-site").exists()
