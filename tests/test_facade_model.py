"""The LabelMeFacade converter, the training network (only where torch is installed) and the shipped
`facade-deeplab` ONNX model (runs with onnxruntime only)."""
from __future__ import annotations

import importlib.util

import cv2
import numpy as np
import pytest

from converters import labelmefacade as lmf
from data.classes import CLASS_ID, NUM_CLASSES, UNLABELED
from data.io import read_label_map
from tasks.segment.model import MODELS_DIR, ModelConfig, OnnxSegmenter

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out

HAVE_TORCH = importlib.util.find_spec("torch") is not None


def _write_rgb_png(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


@pytest.fixture()
def tiny_labelmefacade(tmp_path):
    """Two 4x6 photos with colour-coded labels (one row per upstream class, plus an odd colour)."""
    src = tmp_path / "lmf"
    colours = [(0, 0, 0), (128, 0, 0), (128, 0, 128), (128, 128, 0), (128, 128, 128), (128, 64, 0),
               (0, 128, 128), (0, 128, 0), (0, 0, 128), (12, 34, 56)]
    label = np.zeros((len(colours), 6, 3), np.uint8)
    for i, c in enumerate(colours):
        label[i] = c
    for stem in ("a", "b"):
        _write_rgb_png(src / "labels" / f"{stem}.png", label)
        photo = np.full((len(colours), 6, 3), 100, np.uint8)
        (src / "images").mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(src / "images" / f"{stem}.jpg"), photo)
    (src / "train.txt").write_text("images/a.jpg\n")
    (src / "test.txt").write_text("images/b.jpg\n")
    expected = np.array([UNLABELED, CLASS_ID["building"], CLASS_ID["obstacle"], CLASS_ID["door"],
                         CLASS_ID["ground"], CLASS_ID["ground"], CLASS_ID["sky"], CLASS_ID["vegetation"],
                         CLASS_ID["window"], UNLABELED], np.uint8)
    return src, np.repeat(expected[:, None], 6, axis=1)


def test_colour_to_ids_maps_every_upstream_colour(tiny_labelmefacade):
    src, expected = tiny_labelmefacade
    np.testing.assert_array_equal(lmf.read_labels(src / "labels" / "a.png"), expected)


def test_converter_writes_a_dataset_folder(tiny_labelmefacade, tmp_path):
    src, expected = tiny_labelmefacade
    out = tmp_path / "out"
    assert lmf.main([str(src), str(out), "--split", "test.txt"]) == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == ["b.jpg"]
    labels = read_label_map(out / "labels" / "b.png")
    np.testing.assert_array_equal(labels, expected)
    assert (out / "images" / "b.jpg").read_bytes() == (src / "images" / "b.jpg").read_bytes()
    # without a split: every image
    assert sorted(lmf.convert(src, tmp_path / "all")) == ["a", "b"]


def test_converter_reports_a_missing_split(tiny_labelmefacade, tmp_path):
    src, _ = tiny_labelmefacade
    assert lmf.main([str(src), str(tmp_path / "x"), "--split", "nope.txt"]) == 2


# The shipped model's pinned splits: (count, sha256 of the sorted stems joined by newlines)[:16].
PINNED_SPLITS = {"heldout": (136, "ad5493a92cf7f4fb"), "validation": (20, "75dcc2986e8f06e3"),
                 "recipe_validation": (60, "14b86073dfa76547")}


def test_pinned_splits_are_the_shipped_ones():
    """The held-out images are a file that ships with the model; changing it, or the function
    that reads it, fails here (a changed split would score the model on its training images)."""
    import hashlib
    splits = lmf.pinned_splits()
    for name, (count, digest) in PINNED_SPLITS.items():
        stems = sorted(splits[name])
        assert len(stems) == count, name
        assert hashlib.sha256("\n".join(stems).encode()).hexdigest()[:16] == digest, name
    assert not (splits["heldout"] & splits["validation"] or splits["heldout"] & splits["recipe_validation"]
                or splits["validation"] & splits["recipe_validation"])
    assert all(lmf.heldout(s) for s in splits["heldout"])
    assert not any(lmf.heldout(s) for s in splits["validation"] | splits["recipe_validation"])
    assert not any(lmf.heldout(f"img{i}") for i in range(2000)), "only pinned stems are held out"


def test_heldout_part_of_labelmefacade_is_not_trained_on(shared_dir):
    from training.train_segmenter import split_labelmefacade  # numpy-only at import time
    src = shared_dir / "segmentation" / "labelmefacade"
    train, val = split_labelmefacade(src)
    test_stems, train_stems = lmf.read_split(src, "test.txt"), lmf.read_split(src, "train.txt")
    held = {s for s in test_stems if lmf.heldout(s)}
    splits = lmf.pinned_splits()
    assert held == splits["heldout"] and splits["recipe_validation"] <= set(test_stems)
    assert set(val) == splits["validation"] <= set(train_stems)
    assert not (held | splits["recipe_validation"] | set(val)) & set(train)
    assert len(train) == len(test_stems) + len(train_stems) - 136 - 60 - 20


@pytest.mark.skipif(not HAVE_TORCH, reason="torch is a training extra (pip install .[train])")
def test_network_forward_shape():
    import torch
    from training.train_segmenter import build_model
    for output_stride in (8, 16):
        model = build_model(output_stride).eval()
        n_params = sum(p.numel() for p in model.parameters())
        assert 2e6 < n_params < 2.5e6
        with torch.no_grad():
            out = model(torch.zeros(2, 3, 96, 128))
        assert tuple(out.shape) == (2, NUM_CLASSES, 96, 128)


@pytest.mark.skipif(not HAVE_TORCH, reason="torch is a training extra (pip install .[train])")
def test_rebuilt_ade20k_network_matches_onnxruntime(shared_dir):
    """The torch rebuild of the zoo's DeepLab-v3+ (dequantised, atrous scales folded) gives the
    ONNX graph's logits on a real photo, at the zoo's output stride and input size."""
    import onnxruntime as ort
    import torch
    from data.io import read_rgb
    from training.mobilenet_deeplab import ADE20K_CLASSES, build_mobilenet_deeplab, load_ade20k
    path = shared_dir / "models" / "deeplabv3-mnv2-ade20k" / "model.onnx"
    photo = sorted((shared_dir / "segmentation" / "labelmefacade" / "images").iterdir())[0]
    x = cv2.resize(read_rgb(photo), (513, 513)).astype(np.float32) / 127.5 - 1.0
    expected = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(
        None, {"sub_7": x[None]})[0][0].transpose(2, 0, 1)
    model = build_mobilenet_deeplab(ADE20K_CLASSES, output_stride=8).eval()
    load_ade20k(model, path)
    with torch.no_grad():
        got = model(torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None]).numpy()[0]
    assert np.abs(got - expected).max() < 1e-3 * np.abs(expected).max()
    assert (got.argmax(0) == expected.argmax(0)).mean() > 0.9999


def test_focus_crops_centre_on_windows_and_doors():
    from training.train_segmenter import crop_origin  # numpy-only
    labels = np.full((400, 600), CLASS_ID["building"], np.uint8)
    labels[350:360, 560:570] = CLASS_ID["window"]
    rng = np.random.default_rng(0)
    for _ in range(20):
        y, x = crop_origin(labels, 128, 1.0, rng)
        assert 0 <= y <= 400 - 128 and 0 <= x <= 600 - 128
        assert (labels[y:y + 128, x:x + 128] == CLASS_ID["window"]).any()
    anywhere = [crop_origin(labels, 128, 0.0, rng) for _ in range(50)]
    assert sum((labels[y:y + 128, x:x + 128] == CLASS_ID["window"]).any() for y, x in anywhere) < 25


def test_shipped_model_predicts_labels():
    if not (MODELS_DIR / "facade-deeplab.onnx").is_file():
        pytest.skip("models/facade-deeplab.onnx is not exported yet")
    config = ModelConfig.load("facade-deeplab")
    assert config.num_classes == NUM_CLASSES
    segmenter = OnnxSegmenter(config, threads=1)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (120, 200, 3), dtype=np.uint8)
    image[:40] = (135, 180, 230)  # a sky-coloured band
    labels, confidence = segmenter.predict(image)
    assert labels.shape == (120, 200) and labels.dtype == np.uint8
    assert confidence.shape == (120, 200) and 0.0 <= confidence.min() <= confidence.max() <= 1.0
    assert labels.max() < NUM_CLASSES


# The shipped model on the held-out images of each set (models/MODEL_CARD.md, scored there by
# `python -m training.score_segmenter --subset heldout`), less HELDOUT_MARGIN: per set, pixel accuracy
# and macro F1 over the classes it labels, and F1 of building, window and door.
HELDOUT_MEASURED = {
    "labelmefacade": {"accuracy": 0.8912, "macro_f1": 0.7762, "building": 0.9096, "window": 0.5723, "door": 0.4348},
    "cmp": {"accuracy": 0.9224, "macro_f1": 0.8299, "building": 0.9535, "window": 0.8384, "door": 0.6978},
    "artdeco": {"accuracy": 0.7815, "macro_f1": 0.8590, "building": 0.8523, "window": 0.7410, "door": 0.9125}}
HELDOUT_MARGIN = 0.02


@pytest.mark.parametrize("name", ["labelmefacade", "cmp", "artdeco"])
def test_shipped_model_on_heldout_real_facades(shared_dir, name):
    """The weights, not only the shapes: a model with random or stale weights, a broken
    preprocessing or a wrong class order falls far below these floors."""
    from data.io import read_rgb
    from scoring.segmentation import confusion_matrix, segmentation_scores
    from training.score_segmenter import SETS
    facade_set, folder, _ = SETS[name]
    src = shared_dir / "segmentation" / folder
    segmenter = OnnxSegmenter(ModelConfig.load("facade-deeplab"), threads=2)
    confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    for stem in sorted(facade_set.pinned_splits()["heldout"]):
        image, truth = facade_set.load(src, stem)
        labels, _ = segmenter.predict(read_rgb(image))
        confusion += confusion_matrix(labels, truth)
    scores = segmentation_scores(confusion, facade_set.annotated_ids)
    got = {"accuracy": scores["accuracy"], "macro_f1": scores["f1"],
           **{c: scores["per_class"][c]["f1"] for c in ("building", "window", "door")}}
    measured = HELDOUT_MEASURED[name]
    assert all(got[k] >= measured[k] - HELDOUT_MARGIN for k in measured), (got, measured)


def test_class_offsets_take_back_a_prior_shift():
    from training.train_segmenter import class_offsets, offset_scores  # numpy-only
    rng = np.random.default_rng(0)
    labels = [rng.integers(1, 4, (12, 16)).astype(np.uint8) for _ in range(2)]
    # right class scores 1.0, but class 2 (window) carries a prior of +1.2: everything is "window"
    logits = [np.eye(NUM_CLASSES, dtype=np.float32)[lb].transpose(2, 0, 1) for lb in labels]
    for lg in logits:
        lg[2] += 1.2
    offsets, scores = class_offsets(logits, labels)
    assert scores["accuracy"] == 1.0
    assert offsets[2] - max(offsets[1], offsets[3]) < -0.2
    before = offset_scores(logits, labels, np.zeros(NUM_CLASSES, np.float32))
    assert before["accuracy"] < 0.5


@pytest.mark.skipif(not HAVE_TORCH, reason="torch is a training extra (pip install .[train])")
def test_soft_dice_loss_scores_as_f1_and_ignores_void():
    import torch
    from training.train_segmenter import soft_dice_loss
    labels = torch.tensor([[[1, 1, 2, 2], [3, 4, 5, 6], [7, 7, 0, 0]]])
    confident = torch.nn.functional.one_hot(labels, NUM_CLASSES).permute(0, 3, 1, 2).float() * 60
    assert soft_dice_loss(confident, labels).item() < 1e-3
    # whatever is predicted on void pixels does not count
    wrong_on_void = confident.clone()
    wrong_on_void[0, :, 2, 2:] = 0
    wrong_on_void[0, 2, 2, 2:] = 60
    assert soft_dice_loss(wrong_on_void, labels).item() < 1e-3
    # calling both window pixels building: Dice (2 * overlap + 1) / (predicted + true + 1) is
    # 1/3 for window, 5/7 for building, 1 for the other five classes
    miss = confident.clone()
    miss[0, :, 0, 2:] = 0
    miss[0, 1, 0, 2:] = 60
    expected = 1 - (5 + 1 / 3 + 5 / 7) / 7
    assert soft_dice_loss(miss, labels).item() == pytest.approx(expected, abs=1e-3)


def test_training_refuses_a_render_of_an_evaluation_seed(tmp_path):
    from training.train_segmenter import load_dataset_folder  # numpy-only at import time
    (tmp_path / "gt").mkdir()
    (tmp_path / "gt" / "scene.json").write_text('{"seed": 0}')
    with pytest.raises(SystemExit, match="evaluation seed 0"):
        load_dataset_folder(tmp_path)


def test_export_offsets_name_a_class_and_a_number():
    import argparse
    from training.train_segmenter import class_offset  # numpy-only
    assert class_offset("window=-1") == ("window", -1.0)
    for bad in ("windows=-1", "unlabeled=2", "window=", "window"):
        with pytest.raises(argparse.ArgumentTypeError):
            class_offset(bad)


@pytest.mark.skipif(not HAVE_TORCH, reason="torch is a training extra (pip install .[train])")
def test_a_missing_empty_or_damaged_checkpoint_is_named(tmp_path):
    import torch
    from training.train_segmenter import read_checkpoint
    good = tmp_path / "last.pt"
    torch.save({"model": {}, "state": {"step": 3}, "args": {}}, good)
    assert read_checkpoint(good)["state"]["step"] == 3
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:200])
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    torch.save([1, 2], tmp_path / "list.pt")
    for name, message in (("absent.pt", "no such checkpoint"), ("empty.pt", "not a readable checkpoint"),
                          ("cut.pt", "not a readable checkpoint"), ("text.pt", "not a readable checkpoint"),
                          ("list.pt", "holds no model")):
        with pytest.raises(SystemExit, match=message) as stop:
            read_checkpoint(tmp_path / name)
        assert name in str(stop.value)
