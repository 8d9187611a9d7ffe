"""Segment core: model configs, their errors, and predictions by tiny hand-built models and the shared one.

The tiny ONNX models are written byte by byte (a few protobuf fields), so the tests need no `onnx`
package: input -> [Transpose] -> MatMul(W) -> Add(B) -> [Transpose] -> logits.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tasks import onnx_proto
from data.classes import CLASS_ID
from data.dataset import resize_image, resize_labels, scaled_size
from data.io import InputError, read_rgb
from scoring.segmentation import confusion_matrix, segmentation_scores
from tasks.segment.model import MODELS_DIR, NUM_CLASSES, ClassProbabilities, ClassReduction, ModelConfig, OnnxSegmenter

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out


def tiny_onnx(path: Path, weights, bias, in_shape, out_shape, input_name="image", output_name="logits",
              nchw=False) -> Path:
    """Per-pixel linear classifier: logits = x @ weights + bias, in NHWC or NCHW."""
    nodes, x = [], input_name
    if nchw:
        nodes.append(onnx_proto.node("Transpose", [x], ["x_nhwc"],
                                     attributes=[onnx_proto.ints_attribute("perm", [0, 2, 3, 1])]))
        x = "x_nhwc"
    nodes.append(onnx_proto.node("MatMul", [x, "W"], ["mm"]))
    nodes.append(onnx_proto.node("Add", ["mm", "B"], ["y_nhwc" if nchw else output_name]))
    if nchw:
        nodes.append(onnx_proto.node("Transpose", ["y_nhwc"], [output_name],
                                     attributes=[onnx_proto.ints_attribute("perm", [0, 3, 1, 2])]))
    model = onnx_proto.model("tiny", nodes, [onnx_proto.value_info(input_name, onnx_proto.FLOAT, in_shape)],
                             [onnx_proto.value_info(output_name, onnx_proto.FLOAT, out_shape)],
                             initializers=[onnx_proto.float_tensor("W", weights), onnx_proto.float_tensor("B", bias)])
    path.write_bytes(model)
    return path


# Model classes: 0 = red pixels, 1 = green, 2 = no strong colour, 3 = blue. With no colour the
# probabilities are exactly (0.4, 0.3, 0.3, ~0): model class 0 is the argmax, but classes 1 and 2
# both map to building, whose summed probability 0.6 must win.
WEIGHTS = np.array([[20, 0, 0, 0], [0, 20, 0, 0], [0, 0, 0, 60]], np.float32)
BIAS = np.log(np.array([0.4, 0.3, 0.3, 1e-12], np.float32))
CLASS_MAP = {"sky": [0], "building": [1, 2]}  # model class 3 -> default_class (ground)


def write_config(folder: Path, onnx_name="tiny.onnx", **overrides) -> Path:
    config = {"name": "tiny", "onnx_path": onnx_name, "input_name": "image", "output_name": "logits",
              "layout": "NHWC", "input_size": [16, 16], "mean": [0, 0, 0], "std": [1, 1, 1],
              "num_classes": 4, "class_map": CLASS_MAP, "default_class": "ground"}
    config.update(overrides)
    config = {k: v for k, v in config.items() if v is not ...}
    path = folder / "tiny.json"
    path.write_text(json.dumps(config))
    return path


@pytest.fixture()
def tiny(tmp_path):
    """(config path, onnx path) of a static 16x16 NHWC tiny model."""
    onnx = tiny_onnx(tmp_path / "tiny.onnx", WEIGHTS, BIAS, [1, 16, 16, 3], [1, 16, 16, 4])
    return write_config(tmp_path), onnx


def two_colour_image(h=30, w=40) -> np.ndarray:
    image = np.zeros((h, w, 3), np.uint8)
    image[:, : w // 2] = (255, 0, 0)   # red: sky
    image[:, w // 2:] = (0, 0, 255)    # blue: ground (through default_class)
    return image


SKY, BUILDING, GROUND = CLASS_ID["sky"], CLASS_ID["building"], CLASS_ID["ground"]

# ---------------------------------------------------------------------------------------------
# ModelConfig


def test_load_by_path_resolves_the_onnx_beside_the_json(tiny):
    config_path, onnx = tiny
    config = ModelConfig.load(str(config_path))
    assert config.onnx_path == onnx.resolve() and config.config_path == config_path.resolve()
    assert config.input_size == (16, 16) and config.layout == "NHWC" and config.output_layout == "NHWC"
    assert config.class_map == {0: SKY, 1: BUILDING, 2: BUILDING}
    assert config.default_class == GROUND and config.resize_mode == "resize" and config.keep_aspect
    assert len(config.digest()) == 64 and json.dumps(config.to_dict())


def test_unknown_name_lists_the_shipped_models():
    with pytest.raises(InputError) as error:
        ModelConfig.load("no-such-model")
    message = str(error.value)
    assert "no-such-model" in message and "deeplabv3-ade20k" in message and str(MODELS_DIR) in message
    assert (MODELS_DIR / "facade-deeplab.splits.json").is_file() and "facade-deeplab.splits" not in message


def test_missing_json_path_is_named(tmp_path):
    with pytest.raises(InputError, match="missing.json"):
        ModelConfig.load(str(tmp_path / "missing.json"))


def test_missing_onnx_is_named(tmp_path):
    config_path = write_config(tmp_path, onnx_name="weights/absent.onnx")
    with pytest.raises(InputError, match=r"weights/absent\.onnx.*does not exist"):
        ModelConfig.load(config_path)


@pytest.mark.parametrize("overrides, message", [
    ({"class_map": {"roof": [1]}}, "'roof' is not a class"),
    ({"class_map": {"sky": [0], "building": [0]}}, "mapped to both"),
    ({"class_map": {"sky": [7]}}, "names model class 7 but num_classes is 4"),
    ({"layout": "HWC"}, "layout 'HWC'"),
    ({"resize_mode": "crop"}, "resize_mode 'crop'"),
    ({"input_name": ...}, "lacks input_name"),
    ({"resize_mode": "tile", "input_size": None}, "needs a fixed input_size"),
])
def test_bad_config_fields(tiny, overrides, message):
    config_path = write_config(tiny[0].parent, **overrides)
    with pytest.raises(InputError, match=message):
        ModelConfig.load(config_path)


def test_unreadable_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="broken.json is not readable JSON"):
        ModelConfig.load(path)


# ---------------------------------------------------------------------------------------------
# OnnxSegmenter: validation against the model


@pytest.mark.parametrize("overrides, message", [
    ({"output_name": "scores"}, r"has outputs \['logits'\].*wrong outputs"),
    ({"input_name": "pixels"}, r"has inputs \['image'\]"),
    ({"num_classes": 151}, "has 4 classes but its config.* says num_classes 151"),
    ({"num_classes": None, "class_map": {"sky": [9]}}, "maps model class 9"),
    ({"input_size": [32, 32]}, "takes 16x16"),
    ({"layout": "NCHW"}, "has 16 channels"),
])
def test_model_that_does_not_fit_its_config(tiny, overrides, message):
    config = ModelConfig.load(write_config(tiny[0].parent, **overrides))
    with pytest.raises(InputError, match=message) as error:
        OnnxSegmenter(config, threads=1)
    assert "tiny.onnx" in str(error.value)


def test_corrupt_onnx_file(tmp_path):
    (tmp_path / "tiny.onnx").write_bytes(b"this is not a model")
    with pytest.raises(InputError, match="cannot load ONNX model .*tiny.onnx"):
        OnnxSegmenter(ModelConfig.load(write_config(tmp_path)), threads=1)


# ---------------------------------------------------------------------------------------------
# OnnxSegmenter: predictions


def test_probabilities_of_model_classes_are_summed_per_class_of_ours(tiny):
    segmenter = OnnxSegmenter(ModelConfig.load(tiny[0]), threads=1)
    probabilities = segmenter.probabilities(np.zeros((10, 12, 3), np.uint8))
    assert probabilities.planes[list(probabilities.class_ids).index(BUILDING)].tolist() == [[153] * 12] * 10  # 0.6
    assert np.all(np.abs(np.sum(probabilities.planes, axis=0, dtype=int) - 255) <= len(probabilities.class_ids))
    labels, confidence = segmenter.predict(np.zeros((10, 12, 3), np.uint8))
    assert labels.shape == (10, 12) and labels.dtype == np.uint8 and confidence.dtype == np.float32
    assert (labels == BUILDING).all()  # 0.3 + 0.3 beats the single 0.4 of "sky"
    np.testing.assert_allclose(confidence, 0.6, atol=1 / 255)


@pytest.mark.parametrize("shape", [(7, 9), (1, 1), (1, 2), (4, 1)])
def test_softmax_of_logit_planes_fills_our_class_table(shape):
    """Probabilities quantised as np.round would (to even at halves), labels (argmax over our
    whole class table: the first of equals) and confidence as an (H, W, 8) table would give them,
    for any grid size (OpenCV takes a small array for a scalar where it can)."""
    logits = np.random.default_rng(3).normal(200, 20, (3, *shape)).astype(np.float32)  # exp(200) overflows float32
    logits[:, 0, 0] = [5.0, 7.0, 7.0]  # a tie
    class_ids = np.array([1, 4, 6])
    shifted = np.exp(logits.astype(np.float64) - logits.max(axis=0))
    expected = np.round(shifted / shifted.sum(axis=0) * 255)
    probabilities = ClassProbabilities(logits.copy(), class_ids)
    table = np.concatenate(probabilities.groups, axis=2)  # the grid of our whole class table, as stored
    assert table.shape == (*shape, NUM_CLASSES) and table.dtype == np.uint8
    assert np.abs(table[..., class_ids] - np.moveaxis(expected, 0, 2)).max() <= 1  # float32 softmax: halves round either way
    assert not table[..., [0, 2, 3, 5, 7]].any()  # the classes it cannot produce
    np.testing.assert_array_equal(np.stack(probabilities.planes, axis=2), table[..., class_ids])  # no resizing asked for
    np.testing.assert_array_equal(probabilities.labels, table.argmax(axis=2))
    assert probabilities.labels[0, 0] == 4
    np.testing.assert_array_equal(probabilities.confidence, table.max(axis=2).astype(np.float32) / np.float32(255))


def test_segments_reader_gives_the_probabilities_its_labels_come_from(tmp_path):
    """A 512 x 341 grid (a 3:2 photo's) written and read back for a 1600 x 1067 image: the
    reader's maps are the planes Segment took its labels from, byte for byte, with 0 for the
    classes the model cannot produce, and the labels are their argmax (the first of equals)."""
    from tasks.segment import read_probabilities, write_probabilities
    logits = np.random.default_rng(5).normal(0, 3, (6, 341, 512)).astype(np.float32)
    class_ids = np.array([0, 1, 2, 3, 5, 7])
    probabilities = ClassProbabilities(logits, class_ids, (1067, 1600))
    write_probabilities(tmp_path, "view", probabilities)
    read = read_probabilities(tmp_path, "view", (1067, 1600))
    assert read.shape == (1067, 1600, NUM_CLASSES) and read.dtype == np.uint8
    np.testing.assert_array_equal(read[..., class_ids], np.stack(probabilities.planes, axis=2))
    assert not read[..., [4, 6]].any()
    np.testing.assert_array_equal(probabilities.labels, read.argmax(axis=2))
    np.testing.assert_array_equal(np.round(probabilities.confidence * 255), read.max(axis=2))
    small = read_probabilities(tmp_path, "view", (341, 512))  # the grid itself, as stored
    np.testing.assert_array_equal(small, np.concatenate(probabilities.groups, axis=2))


def test_logits_that_are_not_numbers_give_the_first_class_and_no_confidence():
    logits = np.zeros((3, 2, 2), np.float32)
    logits[1, 0, 0] = np.nan
    probabilities = ClassProbabilities(logits, np.array([2, 3, 5]))
    assert probabilities.labels[0, 0] == 2 and probabilities.confidence[0, 0] == 0
    assert (probabilities.labels.ravel()[1:] == 2).all()  # ties elsewhere: the first class
    np.testing.assert_allclose(probabilities.confidence.ravel()[1:], 1 / 3, rtol=1e-6)


def test_classes_mapped_one_to_one_keep_their_logits_as_the_log_sum_exp_would():
    config = ModelConfig.load(MODELS_DIR / "facade-deeplab.json")  # its classes are ours
    reduction = ClassReduction.of(config, 8)
    assert reduction.one_to_one is not None and list(reduction.class_ids) == list(range(8))
    logits = np.random.default_rng(0).normal(0, 5, (6, 5, 8)).astype(np.float32)
    summed = dataclasses.replace(reduction, one_to_one=None)
    np.testing.assert_allclose(reduction(logits.copy()), summed(logits.copy()), atol=1e-5)
    shuffled = dataclasses.replace(config, class_map={7 - k: v for k, v in config.class_map.items()})
    reversed_reduction = ClassReduction.of(shuffled, 8)
    np.testing.assert_allclose(reversed_reduction(logits.copy()), logits[..., ::-1], atol=1e-6)


@pytest.mark.parametrize("overrides", [{}, {"keep_aspect": False}, {"resize_mode": "tile", "tile_overlap": 4}])
def test_whole_and_tiled_predictions_follow_the_image(tiny, overrides):
    segmenter = OnnxSegmenter(ModelConfig.load(write_config(tiny[0].parent, **overrides)), threads=1)
    image = two_colour_image(30, 40)
    labels, confidence = segmenter.predict(image)
    assert labels.shape == (30, 40) and confidence.shape == (30, 40)
    assert (labels[:, :16] == SKY).all() and (labels[:, 24:] == GROUND).all()
    assert 0 <= confidence.min() and confidence.max() <= 1
    assert confidence[:, :16].min() > 0.99


def test_any_size_nchw_model_is_exact_at_the_image_resolution(tmp_path):
    tiny_onnx(tmp_path / "tiny.onnx", WEIGHTS, BIAS, ["N", 3, "H", "W"], ["N", 4, "H", "W"], nchw=True)
    config = ModelConfig.load(write_config(tmp_path, layout="NCHW", output_layout="NCHW", input_size=None,
                                           size_divisor=8))
    segmenter = OnnxSegmenter(config, threads=1)
    labels, _ = segmenter.predict(two_colour_image(30, 41))  # padded to 32x48 for the model
    assert labels.shape == (30, 41)
    assert (labels[:, :20] == SKY).all() and (labels[:, 20:] == GROUND).all()


def test_predict_batch_equals_predict(tmp_path):
    tiny_onnx(tmp_path / "tiny.onnx", WEIGHTS, BIAS, ["N", 16, 16, 3], ["N", 16, 16, 4])
    segmenter = OnnxSegmenter(ModelConfig.load(write_config(tmp_path)), threads=1)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in ((20, 30), (9, 9), (40, 17))]
    batch = segmenter.predict_batch(images, batch_size=2)
    for image, (labels, confidence) in zip(images, batch):
        one_labels, one_confidence = segmenter.predict(image)
        np.testing.assert_array_equal(labels, one_labels)
        np.testing.assert_allclose(confidence, one_confidence, atol=1e-6)


def test_normalisation_follows_mean_and_std(tiny):
    config = ModelConfig.load(write_config(tiny[0].parent, mean=[0.5, 0.5, 0.5], std=[0.5, 0.25, 0.5]))
    segmenter = OnnxSegmenter(config, threads=1)
    x = segmenter._normalise(np.array([[[0, 255, 255]]], np.uint8))
    np.testing.assert_allclose(x[0, 0], [-1.0, 2.0, 1.0], atol=1e-6)


# ---------------------------------------------------------------------------------------------
# The shared ADE20K model on real photos (skipped without ../shared)

# LabelMeFacade colours (RGB) -> our classes; "various" (0, 0, 0) stays 0 = ignored.
LABELME_COLOURS = {(128, 0, 0): "building", (128, 0, 128): "obstacle", (128, 128, 0): "door",
                   (128, 128, 128): "ground", (128, 64, 0): "ground", (0, 128, 128): "sky",
                   (0, 128, 0): "vegetation", (0, 0, 128): "window"}


def labelme_labels(path: Path) -> np.ndarray:
    rgb = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1].astype(np.int32)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    labels = np.zeros(code.shape, np.uint8)
    for (r, g, b), name in LABELME_COLOURS.items():
        labels[code == (r << 16 | g << 8 | b)] = CLASS_ID[name]
    return labels


@pytest.fixture(scope="module")
def ade_segmenter(shared_dir):
    return OnnxSegmenter(ModelConfig.load("deeplabv3-ade20k"))


def test_shipped_class_map_agrees_with_the_model_labels(shared_dir):
    config = ModelConfig.load("deeplabv3-ade20k")
    labels_txt = config.onnx_path.parent / "labels.txt"
    names = dict(line.split("\t") for line in labels_txt.read_text().splitlines() if line.strip())
    ours = {name.strip(): config.class_map.get(int(i), config.default_class) for i, name in names.items()}
    expected = {"wall": "building", "building": "building", "house": "building", "skyscraper": "building",
                "column": "building", "windowpane": "window", "door": "door", "sky": "sky",
                "tree": "vegetation", "plant": "vegetation", "flower": "vegetation", "grass": "ground",
                "road": "ground", "sidewalk": "ground", "floor": "ground", "earth": "ground",
                "person": "obstacle", "car": "obstacle", "pole": "obstacle", "signboard": "obstacle",
                "fence": "obstacle", "bicycle": "obstacle", "truck": "obstacle", "bus": "obstacle",
                "streetlight": "obstacle"}
    assert {k: ours[k] for k in expected} == {k: CLASS_ID[v] for k, v in expected.items()}
    assert config.num_classes == 151 and config.input_size == (513, 513)


# Pooled pixel accuracy measured on these four images at 512 px: 0.905 (sky F1 0.89, building 0.92); margin 0.055.
MIN_ACCURACY = 0.85


def test_shared_model_on_labelmefacade(shared_dir, ade_segmenter):
    root = shared_dir / "segmentation" / "labelmefacade"
    names = [line.strip() for line in (root / "test.txt").read_text().splitlines() if line.strip()][:4]
    confusion = np.zeros((8, 8), np.int64)
    for name in names:
        image = read_rgb(root / name)
        truth = labelme_labels(root / "labels" / f"{Path(name).stem}.png")
        size = scaled_size(image.shape[1], image.shape[0], 512)
        image, truth = resize_image(image, size), resize_labels(truth, size)
        labels, confidence = ade_segmenter.predict(image)
        assert labels.shape == truth.shape and confidence.shape == truth.shape
        assert confidence.min() >= 0 and confidence.max() <= 1
        confusion += confusion_matrix(labels, truth)
    scores = segmentation_scores(confusion)
    per_class = scores["per_class"]
    assert per_class["sky"]["f1"] > 0.8 and per_class["building"]["f1"] > 0.8
    assert scores["accuracy"] > MIN_ACCURACY, scores


def test_segment_stage_defaults_to_the_shipped_model_on_photos_without_labels(tmp_path):
    """A fresh clone segments a user's photos: no labels/ needed, the shipped model by default."""
    import luigi

    from data.io import read_json, write_png
    from tasks.segment import Segment, SegmentedImages
    dataset = tmp_path / "photos"
    (dataset / "images").mkdir(parents=True)
    for name in ("a", "b"):
        write_png(dataset / "images" / f"{name}.png", two_colour_image(48, 64))
    task = Segment(dataset=str(dataset), output_root=str(tmp_path / "out"))
    assert task.segmenter == "facade-deeplab"  # luigi.cfg's default
    assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
    out = SegmentedImages(task.output().path)
    labels, confidence = out.labels("a"), out.confidence("a")
    assert labels.shape == confidence.shape == (48, 64) and labels.max() <= 7
    # every class's probability is kept (to 1/255): its most probable class is the label
    probabilities = out.probabilities("a")
    assert probabilities.shape == (48, 64, 8) and probabilities.dtype == np.uint8
    assert np.all(np.abs(probabilities.astype(int).sum(axis=2) - 255) <= 4)
    np.testing.assert_array_equal(labels, probabilities.argmax(axis=2))  # as Segment's own, resized alike
    np.testing.assert_array_equal(np.round(confidence * 255), probabilities.max(axis=2))
    assert read_json(f"{task.output().path}/stage.json")["params"]["segmenter"] != "gt"


def test_images_in_flight_give_the_files_of_one_at_a_time(tmp_path, monkeypatch):
    """Two images segmented at once in threads, each network on its share of the CPUs, write what
    one at a time writes, rows in order."""
    import luigi

    import tasks.segment as segment
    from data.dataset import Dataset
    from data.io import write_png
    from tasks.ingest import Ingest, IngestedImages
    dataset = tmp_path / "photos"
    (dataset / "images").mkdir(parents=True)
    rng = np.random.default_rng(5)
    for name in ("c", "a", "d", "b", "e"):
        write_png(dataset / "images" / f"{name}.png", rng.integers(0, 256, (40, 56, 3), dtype=np.uint8))
    ingest = Ingest(dataset=str(dataset), output_root=str(tmp_path / "out"))
    assert luigi.build([ingest], local_scheduler=True, workers=1, log_level="WARNING")
    images = IngestedImages(ingest.output().path)
    in_flight, network_threads = [], []

    def map_in_threads(function, items, threads):
        in_flight.append(threads)
        return threads_map(function, items, threads)

    def onnx_segmenter(config, threads=None):
        network_threads.append(threads)
        return segmenter_class(config, threads)

    threads_map, segmenter_class = segment.map_in_threads, segment.OnnxSegmenter
    monkeypatch.setattr(segment, "map_in_threads", map_in_threads)
    monkeypatch.setattr(segment, "OnnxSegmenter", onnx_segmenter)
    monkeypatch.setattr(segment, "default_threads", lambda: 2)
    written = {}
    for pixels in (segment.TWO_IN_FLIGHT_PIXELS, 0):  # 0: every image too large for two at a time
        monkeypatch.setattr(segment, "TWO_IN_FLIGHT_PIXELS", pixels)
        out = tmp_path / f"segment-{pixels}"
        rows = segment.segment_images(images, images.names, Dataset(dataset), "facade-deeplab", out)
        assert rows["name"] == images.names
        written[pixels] = ({p.relative_to(out): cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in out.rglob("*.png")},
                           rows["mean_confidence"])
    assert in_flight == [2, 1] and network_threads == [1, 1, 2]  # a session per image in flight
    (two, two_confidence), (one, one_confidence) = written.values()
    assert sorted(two) == sorted(one) and len(one) == 5 * 4
    assert all(np.array_equal(two[path], one[path]) for path in one)
    assert two_confidence == one_confidence
