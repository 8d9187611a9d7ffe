"""Fine-tune the project's facade segmenter (`models/facade-deeplab`) on the CPU from the DeepLab
model zoo's ADE20K weights, and export it to ONNX.

    python -m training.train_segmenter train --out runs/facade [--minutes 80] [--resume]
    python -m training.train_segmenter export --checkpoint runs/facade/last.pt --offsets window=-1 --out models/facade-deeplab.onnx

Export folds one logit offset per class into the classifier's bias: given (`--offsets`), or fitted on
the validation images (`class_offsets`, macro F1; `--no-calibrate` skips it). The shipped model takes
one given offset, chosen on the recipe-validation images and a training synthetic scene; the fitted
ones lowered recipe-validation macro F1 (models/MODEL_CARD.md).

The network is DeepLab-v3+ with a MobileNetV2 encoder (training.mobilenet_deeplab), every layer
initialised from `../shared/models/deeplabv3-mnv2-ade20k/model.onnx` (`--init`) and our 8-class
classifier from the rows of the matching ADE20K classes (HEAD_INIT). Its input is NCHW float32 RGB
as x / 127.5 - 1 (MEAN, STD); its output is NCHW logits of our 8 classes (data.classes; class 0
"unlabeled" is never a training target), at the input's size.

Data (training_sources), each source drawn at its own share of the samples:
- LabelMeFacade (`../shared/segmentation/labelmefacade`, colour codes mapped by
  converters.labelmefacade), every class; the rest of the shares;
- CMP Facade and Paris Art-Deco (`--cmp`, `--artdeco`: converters.cmpfacade, converters.parisartdeco),
  facades with every window and door drawn but nothing in front annotated: building / window / door
  (and sky in Art-Deco), with what the ADE20K model is sure is a tree, car, person or pole masked
  (mask_occluders);
- renders of the built-in synthetic scene with training seeds (1-999; `scenes.layout.TRAINING_SEEDS`)
  (`--synthetic DIR ...`, dataset folders written by `python -m scenes.synthetic`).
Splits are pinned per source in models/*.splits.json (converters.facade_set): validation (logged,
best.pt) and recipe_validation (choosing between recipes) and heldout (scored once per shipped model)
are never trained on; the held-out images are never read here.

torch is imported only in this module (a training extra: `pip install .[train]`); the pipeline
runs the exported ONNX model with onnxruntime.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from data.classes import CLASS_ID, CLASS_NAMES, NUM_CLASSES, SCORED_CLASSES, UNLABELED
from data.io import read_label_map, read_rgb
from converters import labelmefacade as lmf
from converters.cmpfacade import CMP_FACADE
from converters.facade_set import FacadeSet
from converters.parisartdeco import PARIS_ARTDECO
from data.dataset import Dataset
from scenes.layout import TRAINING_SEEDS, is_training_seed
from training.mobilenet_deeplab import MEAN, STD

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_SEGMENTATION = REPO_ROOT.parent / "shared" / "segmentation"
DEFAULT_LMF = SHARED_SEGMENTATION / "labelmefacade"
DEFAULT_CMP = SHARED_SEGMENTATION / "cmp-facade-base"
DEFAULT_ARTDECO = SHARED_SEGMENTATION / "paris-artdeco"
DEFAULT_INIT = REPO_ROOT.parent / "shared" / "models" / "deeplabv3-mnv2-ade20k" / "model.onnx"
# Our classes' classifier rows start as the mean of these ADE20K classes' rows (ids as in the zoo's
# labels.txt + 1): wall, building, house; windowpane; door; sky; tree, plant; road, sidewalk; car, person.
HEAD_INIT = {"building": [1, 2, 26], "window": [9], "door": [15], "sky": [3], "vegetation": [5, 18],
             "ground": [7, 12], "obstacle": [21, 13]}
FOCUS_CLASSES = ("window", "door")   # classes that crops are centred on, `--focus-share` of the time
WORK_SIDE = 512       # images are kept (and inferred) with their longest side at this size
# Facade-only sets label what stands in front of the wall as the wall: where the ADE20K model gives
# these of its classes (ids as in the zoo's labels.txt + 1) this probability together, the label is
# dropped (grown by OCCLUDER_GROW_PX), so that a tree is never taught as building: tree, person,
# plant, car, signboard, bus, truck, streetlight, pole, van, bicycle.
ADE20K_OCCLUDERS = [5, 13, 18, 21, 44, 81, 84, 88, 94, 103, 128]
OCCLUDER_CONFIDENCE = 0.5
OCCLUDER_GROW_PX = 5
# The facade-only sources, by their name in the logs and split.json.
FACADE_ONLY = {"cmp": CMP_FACADE, "artdeco": PARIS_ARTDECO}
SIZE_DIVISOR = 16


# ---------------------------------------------------------------------------------------------
# Data (numpy only)
# ---------------------------------------------------------------------------------------------
def _fit_long_side(image: np.ndarray, labels: np.ndarray, side: int = WORK_SIDE):
    h, w = labels.shape
    s = side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    return image, labels


def split_labelmefacade(src: Path) -> tuple[list[str], list[str]]:
    """(train stems, validation stems) from the pinned splits; recipe validation and held-out
    images are in neither."""
    splits = lmf.pinned_splits()
    left_out = splits["validation"] | splits["recipe_validation"] | splits["heldout"]
    stems = lmf.read_split(src, "train.txt") + lmf.read_split(src, "test.txt")
    return sorted(s for s in stems if s not in left_out), sorted(splits["validation"])


def load_labelmefacade(src: Path, stems: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for stem in stems:
        rgb = read_rgb(lmf.image_path(src, stem))
        ids = lmf.read_labels(Path(src) / "labels" / f"{stem}.png")
        out.append(_fit_long_side(rgb, ids))
    return out


def load_facade_set(facade_set: FacadeSet, src: Path, stems: list[str]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(photo, class ids) at the working size for `stems` of a facade set (CMP, Art-Deco)."""
    out = []
    for stem in stems:
        image, ids = facade_set.load(src, stem)
        out.append(_fit_long_side(read_rgb(image), ids))
    return out


def mask_occluders(samples: list[tuple[np.ndarray, np.ndarray]], cache: Path) -> tuple[list, float]:
    """`samples` with the labels of what stands in front of the facade set to unlabeled (see
    OCCLUDER_CLASSES), and the share of labelled pixels dropped. The ADE20K model's occluder maps are
    kept in `cache` (an .npz of one mask per sample), so a resumed run drops the same pixels."""
    if cache.is_file():
        with np.load(cache) as stored:
            masks = [stored[f"m{i}"] for i in range(len(samples))]
    else:
        from tasks.segment.model import MODELS_DIR, ModelConfig, OnnxSegmenter
        ade20k = MODELS_DIR / "deeplabv3-ade20k.json"
        config = dict(json.loads(ade20k.read_text()), default_class="building",
                      class_map={"obstacle": ADE20K_OCCLUDERS})   # P(obstacle) = the occluders' sum
        segmenter = OnnxSegmenter(ModelConfig.from_dict(config, ade20k))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * OCCLUDER_GROW_PX + 1,) * 2)
        masks = []
        for rgb, _ in samples:
            probabilities = segmenter.probabilities(rgb)
            sure = probabilities.labels == CLASS_ID["obstacle"]
            sure &= probabilities.confidence >= OCCLUDER_CONFIDENCE
            masks.append(cv2.dilate(sure.astype(np.uint8), kernel) > 0)
        tmp = cache.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **{f"m{i}": m for i, m in enumerate(masks)})
        os.replace(tmp, cache)
    dropped = labelled = 0
    out = []
    for (rgb, ids), mask in zip(samples, masks):
        valid = ids != UNLABELED
        labelled += int(valid.sum())
        dropped += int((valid & mask).sum())
        out.append((rgb, np.where(mask, np.uint8(UNLABELED), ids)))
    return out, dropped / max(labelled, 1)


def load_dataset_folder(folder: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """A contract dataset folder (images/, labels/ with class ids), e.g. a synthetic render; a
    render of an evaluation seed is refused (those scenes score models, they never train them)."""
    folder = Path(folder)
    scene = Dataset(folder).gt_scene_path
    if scene.is_file():
        seed = json.loads(scene.read_text()).get("seed")
        if seed is not None and not is_training_seed(int(seed)):
            raise SystemExit(f"{folder} is the synthetic scene of evaluation seed {seed}: render training "
                             f"scenes with seeds {TRAINING_SEEDS.start}-{TRAINING_SEEDS.stop - 1}")
    out = []
    for image in sorted((folder / "images").iterdir()):
        label = folder / "labels" / f"{image.stem}.png"
        if label.is_file():
            out.append(_fit_long_side(read_rgb(image), read_label_map(label)))
    if not out:
        raise SystemExit(f"no images with labels in {folder}")
    return out


def crop_origin(labels: np.ndarray, crop: int, focus_share: float, rng: np.random.Generator) -> tuple[int, int]:
    """Top-left corner of a crop: anywhere, or (`focus_share` of the time, where there are any)
    centred on a pixel of one of FOCUS_CLASSES, so that small, rare windows and doors are seen
    more often than their share of pixels."""
    h, w = labels.shape
    if rng.random() < focus_share:
        present = [CLASS_ID[c] for c in FOCUS_CLASSES if (labels == CLASS_ID[c]).any()]
        if present:
            ys, xs = np.nonzero(labels == present[int(rng.integers(len(present)))])
            i = int(rng.integers(len(ys)))
            return (int(np.clip(ys[i] - crop // 2, 0, h - crop)), int(np.clip(xs[i] - crop // 2, 0, w - crop)))
    return int(rng.integers(0, h - crop + 1)), int(rng.integers(0, w - crop + 1))


def augment(image: np.ndarray, labels: np.ndarray, crop: int, rng: np.random.Generator, focus_share: float = 0.0):
    """Random scale (0.5-1.5 of the working size), crop (padded with void; see crop_origin), flip,
    colour jitter."""
    s = float(np.exp(rng.uniform(np.log(0.5), np.log(1.5))))
    h, w = labels.shape
    size = (max(8, round(w * s)), max(8, round(h * s)))
    image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
    labels = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    h, w = labels.shape
    ph, pw = max(0, crop - h), max(0, crop - w)
    if ph or pw:
        mean_rgb = tuple(int(255 * m) for m in MEAN)
        image = cv2.copyMakeBorder(image, 0, ph, 0, pw, cv2.BORDER_CONSTANT, value=mean_rgb)
        labels = cv2.copyMakeBorder(labels, 0, ph, 0, pw, cv2.BORDER_CONSTANT, value=UNLABELED)
        h, w = labels.shape
    y, x = crop_origin(labels, crop, focus_share, rng)
    image, labels = image[y:y + crop, x:x + crop], labels[y:y + crop, x:x + crop]
    if rng.random() < 0.5:
        image, labels = image[:, ::-1], labels[:, ::-1]
    img = image.astype(np.float32) / 255.0
    img = img * rng.uniform(0.7, 1.3) + rng.uniform(-0.1, 0.1)              # brightness, offset
    grey = img.mean(axis=2, keepdims=True)
    img = grey + (img - grey) * rng.uniform(0.6, 1.4)                         # saturation
    img = img * rng.uniform(0.9, 1.1, size=3).astype(np.float32)              # colour balance
    img = np.clip(img, 0.0, 1.0)
    img = (img - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(img.transpose(2, 0, 1)), np.ascontiguousarray(labels)


def normalise(rgb: np.ndarray) -> np.ndarray:
    """(3, h, w) float32 model input from an RGB uint8 image."""
    img = (rgb.astype(np.float32) / 255.0 - np.asarray(MEAN, np.float32)) / np.asarray(STD, np.float32)
    return np.ascontiguousarray(img.transpose(2, 0, 1))


def pad_to(x: np.ndarray, divisor: int = SIZE_DIVISOR) -> np.ndarray:
    c, h, w = x.shape
    H, W = -(-h // divisor) * divisor, -(-w // divisor) * divisor
    out = np.zeros((c, H, W), np.float32)
    out[:, :h, :w] = x
    return out


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------
def build_model(output_stride: int = 16):
    """The network (torch.nn.Module), without weights; see training.mobilenet_deeplab."""
    from training.mobilenet_deeplab import build_mobilenet_deeplab
    return build_mobilenet_deeplab(NUM_CLASSES, output_stride)


def pretrained_model(init: Path, output_stride: int):
    """The network with the zoo's ADE20K weights and our classifier rows from HEAD_INIT."""
    from training.mobilenet_deeplab import ade20k_weights, init_head_from_ade20k, load_ade20k
    if not Path(init).is_file():
        raise SystemExit(f"{init}: the ADE20K model to start from is missing (see ../shared/README.md); pass --init")
    model = build_model(output_stride)
    try:
        weights = ade20k_weights(init)
        load_ade20k(model, init, weights)
    except Exception as error:   # an ONNX file that is not the zoo's graph, or not ONNX at all
        raise SystemExit(f"{init}: not the zoo's DeepLab-v3+ MobileNetV2 ADE20K model ({error}); pass --init") from None
    init_head_from_ade20k(model, weights[-1], {CLASS_ID[name]: ids for name, ids in HEAD_INIT.items()})
    return model


# ---------------------------------------------------------------------------------------------
# Evaluation helpers
# ---------------------------------------------------------------------------------------------
def predict_logits(model, rgb: np.ndarray) -> np.ndarray:
    """(classes, h, w) float32 logits for an image already at the working size (torch)."""
    import torch
    x = pad_to(normalise(rgb))
    with torch.no_grad():
        logits = model(torch.from_numpy(x)[None].contiguous(memory_format=torch.channels_last)).float()
    return logits[0, :, :rgb.shape[0], :rgb.shape[1]].numpy()


def predict_numpy(model, rgb: np.ndarray) -> np.ndarray:
    """(h, w) uint8 labels of our classes for an image already at the working size (torch)."""
    return predict_logits(model, rgb).argmax(0).astype(np.uint8)


def evaluate(model, samples, classes=SCORED_CLASSES) -> dict:
    """Segmentation scores over `classes` (a facade-only source: the classes it annotates)."""
    from scoring.segmentation import confusion_matrix, segmentation_scores
    model.eval()
    confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    for rgb, labels in samples:
        confusion += confusion_matrix(predict_numpy(model, rgb), labels)
    model.train()
    return segmentation_scores(confusion, classes)


def offset_scores(logits: list[np.ndarray], labels: list[np.ndarray], offsets: np.ndarray) -> dict:
    """Segmentation scores of argmax(logits + offsets per class) against labels."""
    from scoring.segmentation import confusion_matrix, segmentation_scores
    confusion = np.zeros((NUM_CLASSES, NUM_CLASSES), np.int64)
    for lg, lb in zip(logits, labels):
        confusion += confusion_matrix((lg + offsets[:, None, None]).argmax(0).astype(np.uint8), lb)
    return segmentation_scores(confusion)


def class_offsets(logits: list[np.ndarray], labels: list[np.ndarray], grid=np.arange(-1.5, 1.51, 0.25),
                  rounds: int = 2) -> tuple[np.ndarray, dict]:
    """Per-class logit offsets that maximise macro F1 on (logits, labels), by coordinate descent
    over `grid`; returns (offsets (classes,), scores with them).

    The class-weighted loss shifts the classifier's priors towards rare classes (recall above
    precision); an offset per class, folded into the classifier's bias, takes that shift back.
    """
    offsets = np.zeros(NUM_CLASSES, np.float32)
    best = offset_scores(logits, labels, offsets)
    for _ in range(rounds):
        for c in SCORED_CLASSES:
            for value in grid:
                trial = offsets.copy()
                trial[c] = value
                scores = offset_scores(logits, labels, trial)
                if scores["f1"] > best["f1"] + 1e-4:
                    best, offsets = scores, trial
    return offsets, best


def class_weights(samples, power: float = 0.5, clip: float = 5.0) -> np.ndarray:
    """Per-class loss weights ~ frequency^-power over the scored classes (mean 1, clipped)."""
    counts = np.zeros(NUM_CLASSES, np.float64)
    for _, labels in samples:
        counts += np.bincount(labels.ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    freq = counts[1:] / counts[1:].sum()
    w = np.where(freq > 0, np.maximum(freq, 1e-4) ** -power, 0.0)
    w = w / w[w > 0].mean()
    w = np.minimum(w, clip)
    return np.concatenate([[0.0], w]).astype(np.float32)


def soft_dice_loss(logits, labels):
    """1 - the mean over the scored classes of the batch's soft Dice (a soft F1 of the softmax
    probabilities), void pixels excluded: a loss that scores a class as the evaluation does, so a
    rare class such as window weighs as much as building (torch, float32 logits)."""
    import torch.nn.functional as F
    valid = (labels != UNLABELED).unsqueeze(1)
    probs = logits.softmax(dim=1) * valid
    onehot = F.one_hot(labels, NUM_CLASSES).permute(0, 3, 1, 2).float() * valid
    dims = (0, 2, 3)
    inter, total = (probs * onehot).sum(dims), probs.sum(dims) + onehot.sum(dims)
    dice = (2 * inter + 1.0) / (total + 1.0)
    return 1.0 - dice[list(SCORED_CLASSES)].mean()


# ---------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------
def training_sources(args, out: Path, say) -> tuple[dict[str, tuple[list, float]], dict[str, list]]:
    """({source: (training samples, sampling share)}, {source: validation samples}).

    LabelMeFacade and the synthetic renders label every class; CMP and Art-Deco label the facade only
    (their occluders masked, see mask_occluders), so each source is drawn at its own share and none
    swamps the others; LabelMeFacade takes what the other shares leave."""
    train_stems, val_stems = split_labelmefacade(args.data)
    split = {"labelmefacade": {"train": train_stems, "validation": val_stems}}
    sources = {"labelmefacade": load_labelmefacade(args.data, train_stems)}
    val = {"labelmefacade": load_labelmefacade(args.data, val_stems)}
    shares = {}
    for name, src, share in (("cmp", args.cmp, args.cmp_share), ("artdeco", args.artdeco, args.artdeco_share)):
        facade_set = FACADE_ONLY[name]
        if not share:
            continue
        facade_set.check_folder(src)
        stems = facade_set.select(facade_set.all_stems(src), "trainable")
        split[name] = {"train": stems, "validation": sorted(facade_set.pinned_splits()["validation"])}
        sources[name], dropped = mask_occluders(load_facade_set(facade_set, src, stems),
                                                out / f"occluders-{name}.npz")
        val[name] = load_facade_set(facade_set, src, split[name]["validation"])
        shares[name] = share
        say(f"{facade_set.title}: {dropped * 100:.1f} % of the labelled training pixels masked as occluders")
    if args.synthetic:
        sources["synthetic"] = [s for folder in args.synthetic for s in load_dataset_folder(folder)]
        shares["synthetic"] = args.synthetic_share
    shares["labelmefacade"] = 1.0 - sum(shares.values())
    if shares["labelmefacade"] <= 0:
        raise SystemExit("--cmp-share, --artdeco-share and --synthetic-share leave no share for LabelMeFacade")
    (out / "split.json").write_text(json.dumps(split, indent=1))
    return {name: (samples, shares[name]) for name, samples in sources.items()}, val


def validate(model, val: dict[str, list], state: dict, losses: list, say) -> dict:
    """Scores on each source's validation images, logged and kept in state["history"]; returns
    {"f1": the sources' mean macro F1, "per_source": their scores}."""
    per_source = {name: evaluate(model, samples, FACADE_ONLY[name].annotated_ids if name in FACADE_ONLY
                                 else SCORED_CLASSES)
                  for name, samples in val.items()}
    f1 = float(np.mean([scores["f1"] for scores in per_source.values()]))
    state["history"].append({"step": state["step"], "minutes": state["elapsed"] / 60,
                             "loss": float(np.mean(losses[-50:])) if losses else None, "f1": f1,
                             "per_source": {name: {"accuracy": sc["accuracy"], "f1": sc["f1"],
                                                   **{f"{c}_f1": sc["per_class"][c]["f1"]
                                                      for c in ("building", "window", "door")}}
                                            for name, sc in per_source.items()}})
    for name, scores in per_source.items():
        say(f"validation step {state['step']} {name}: pixel accuracy {scores['accuracy']:.4f} macro F1 "
            f"{scores['f1']:.4f} | " + " ".join(f"{n} {v['f1']:.2f}" for n, v in scores["per_class"].items()
                                                if v["f1"] is not None))
    return {"f1": f1, "per_source": per_source}


def train(args) -> int:
    import torch
    import torch.nn.functional as F

    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = open(out / "train.log", "a", buffering=1)

    def say(msg):
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        log.write(line + "\n")

    t0 = time.perf_counter()
    sources, val = training_sources(args, out, say)
    say("data: " + ", ".join(f"{name} {len(samples)} train (share {share:.2f})" for name, (samples, share)
                             in sources.items()) + "; validation " + ", ".join(
        f"{name} {len(samples)}" for name, samples in val.items()) + f" ({time.perf_counter() - t0:.0f} s to load)")
    weights = class_weights([s for samples, _ in sources.values() for s in samples], power=args.weight_power)
    say("class weights: " + ", ".join(f"{CLASS_NAMES[c]} {weights[c]:.2f}" for c in SCORED_CLASSES))

    model = pretrained_model(args.init, args.output_stride).to(memory_format=torch.channels_last)
    n_params = sum(p.numel() for p in model.parameters())
    say(f"model: {n_params / 1e6:.2f} M parameters, output stride {args.output_stride}, from {args.init}")
    head = list(model.classifier.parameters())
    body = [p for name, p in model.named_parameters() if not name.startswith("classifier.")]
    opt = torch.optim.AdamW([{"params": body, "lr_scale": 1.0}, {"params": head, "lr_scale": args.head_lr_scale}],
                            lr=args.lr, weight_decay=args.weight_decay)
    state = {"step": 0, "elapsed": 0.0, "best_f1": -1.0, "history": []}
    last = out / "last.pt"
    if args.resume and last.is_file():
        ck = read_checkpoint(last)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        state = ck["state"]
        say(f"resumed from {last} at step {state['step']} ({state['elapsed'] / 60:.1f} min trained)")
    rng = np.random.default_rng([args.seed, state["step"]])
    weight_t = torch.from_numpy(weights)
    budget = args.minutes * 60.0

    def save(path, scores=None):
        tmp = path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "state": state,
                    "scores": scores, "args": {k: str(v) for k, v in vars(args).items()}}, tmp)
        os.replace(tmp, path)

    def lr_at(progress):
        warm = 0.03
        if progress < warm:
            return args.lr * (0.1 + 0.9 * progress / warm)
        return args.lr * max(0.0, 1.0 - (progress - warm) / (1 - warm)) ** 0.9 + 1e-5

    pools = [samples for samples, _ in sources.values()]
    pool_shares = np.array([share for _, share in sources.values()]) / sum(share for _, share in sources.values())
    model.train()
    tick, losses, last_val = time.perf_counter(), [], time.perf_counter()
    while True:
        progress = max(state["elapsed"] / budget, state["step"] / args.max_steps if args.max_steps else 0.0)
        if progress >= 1.0:
            break
        for g in opt.param_groups:
            g["lr"] = lr_at(progress) * g["lr_scale"]
        xs, ys = [], []
        for _ in range(args.batch):
            pool = pools[int(rng.choice(len(pools), p=pool_shares))]
            im, lb = pool[int(rng.integers(len(pool)))]
            x, y = augment(im, lb, args.crop, rng, args.focus_share)
            xs.append(x)
            ys.append(y)
        x = torch.from_numpy(np.stack(xs)).contiguous(memory_format=torch.channels_last)
        y = torch.from_numpy(np.stack(ys).astype(np.int64))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
            logits = model(x)
        logits = logits.float()
        loss = F.cross_entropy(logits, y, weight=weight_t, ignore_index=UNLABELED)
        if args.dice_weight:
            loss = loss + args.dice_weight * soft_dice_loss(logits, y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        now = time.perf_counter()
        state["elapsed"] += now - tick
        tick = now
        state["step"] += 1
        losses.append(loss.item())
        if state["step"] % args.log_every == 0:
            say(f"step {state['step']} loss {np.mean(losses[-args.log_every:]):.4f} lr {lr_at(progress):.2e} "
                f"{state['elapsed'] / 60:.1f}/{args.minutes:.0f} min")
        if now - last_val >= args.val_minutes * 60 or progress >= 1.0:
            scores = validate(model, val, state, losses, say)
            if scores["f1"] > state["best_f1"]:
                state["best_f1"] = scores["f1"]
                save(out / "best.pt", scores)
                say(f"new best macro F1 {scores['f1']:.4f}: {out / 'best.pt'}")
            save(last, scores)
            last_val = tick = time.perf_counter()  # validation time is not training time
    scores = validate(model, val, state, losses, say)
    if scores["f1"] > state["best_f1"]:
        state["best_f1"] = scores["f1"]
        save(out / "best.pt", scores)
    save(last, scores)
    say(f"done: {state['step']} steps, {state['elapsed'] / 60:.1f} min training, final validation "
        f"mean macro F1 {scores['f1']:.4f} over the sources, best {state['best_f1']:.4f}")
    return 0


# ---------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------
def read_checkpoint(path: Path) -> dict:
    """A checkpoint as train saved it; a missing or unreadable file stops with its name."""
    import torch
    if not Path(path).is_file():
        raise SystemExit(f"{path}: no such checkpoint (train writes RUN/last.pt and RUN/best.pt)")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except (EOFError, RuntimeError, pickle.UnpicklingError) as error:
        raise SystemExit(f"{path}: not a readable checkpoint ({error.__class__.__name__}); it is empty or "
                         f"damaged: take the run's other checkpoint or train again") from None
    if not isinstance(ck, dict) or "model" not in ck:
        raise SystemExit(f"{path}: not a checkpoint that train wrote (it holds no model)")
    return ck


def load_checkpoint(path: Path):
    ck = read_checkpoint(path)
    if "output_stride" not in ck.get("args", {}):
        raise SystemExit(f"{path}: a checkpoint of another network (the model trained from scratch before "
                         f"2026-12-15?); train a new one with this module")
    model = build_model(int(ck["args"]["output_stride"]))
    model.load_state_dict(ck["model"])
    model.eval()
    return model, ck


def export(args) -> int:
    import torch
    import onnxruntime as ort

    model, ck = load_checkpoint(args.checkpoint)
    model = model.float().eval()
    src = Path(args.data)
    _, val_stems = split_labelmefacade(src)
    val = load_labelmefacade(src, val_stems)
    offsets = np.zeros(NUM_CLASSES, np.float32)
    if args.offsets:
        for name, value in args.offsets:
            offsets[CLASS_ID[name]] = value
        print("class offsets (given): " + ", ".join(f"{name} {value:+.2f}" for name, value in args.offsets))
    elif args.calibrate:
        logits, labels = [predict_logits(model, rgb) for rgb, _ in val], [lb for _, lb in val]
        before = offset_scores(logits, labels, offsets)
        offsets, after = class_offsets(logits, labels)
        print("class offsets (validation macro F1): " + ", ".join(
            f"{CLASS_NAMES[c]} {offsets[c]:+.2f}" for c in SCORED_CLASSES)
            + f"; validation accuracy {before['accuracy']:.4f} -> {after['accuracy']:.4f}, "
              f"macro F1 {before['f1']:.4f} -> {after['f1']:.4f}")
    with torch.no_grad():
        model.classifier.bias += torch.from_numpy(offsets)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, 3, 512, 512)
    torch.onnx.export(model, (dummy,), str(out), input_names=["image"], output_names=["logits"],
                      opset_version=args.opset, dynamo=False,
                      dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                                    "logits": {0: "batch", 2: "height", 3: "width"}})
    size_mb = out.stat().st_size / 1e6
    print(f"wrote {out} ({size_mb:.1f} MB, opset {args.opset}) from {args.checkpoint} "
          f"(step {ck['state']['step']}, the run's best validation F1 {ck['state']['best_f1']:.4f})")
    # Check against torch on real images (working size, padded to the size divisor).
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    seen = set(val_stems)
    more = [s for s in lmf.read_split(src, "train.txt") if s not in seen]
    check = (val + load_labelmefacade(src, more[:max(0, args.check_images - len(val))]))[:args.check_images]
    agree = total = 0
    for rgb, _ in check:
        x = pad_to(normalise(rgb))[None]
        with torch.no_grad():
            ref = model(torch.from_numpy(x)).numpy()
        got = session.run(["logits"], {"image": x})[0]
        agree += int((ref.argmax(1) == got.argmax(1)).sum())
        total += ref.shape[2] * ref.shape[3]
    share = agree / total
    print(f"ONNX vs torch argmax agreement on {len(check)} real images: {share * 100:.4f} % of {total} pixels")
    return 0 if share >= 0.999 else 1


def class_offset(text: str) -> tuple[str, float]:
    """`window=-0.5` -> ("window", -0.5), for --offsets."""
    name, _, value = text.partition("=")
    if name not in CLASS_ID or name == CLASS_NAMES[UNLABELED]:
        raise argparse.ArgumentTypeError(f"{name!r} is not a class: one of {', '.join(CLASS_NAMES[c] for c in SCORED_CLASSES)}")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give CLASS=VALUE, e.g. window=-0.5") from None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m training.train_segmenter",
                                     description="Train the facade DeepLab segmenter on the CPU; export it to ONNX.")
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train (or --resume) a model; checkpoints last.pt and best.pt in --out")
    t.add_argument("--data", type=Path, default=DEFAULT_LMF, help="LabelMeFacade folder (default ../shared/...)")
    t.add_argument("--synthetic", type=Path, nargs="*", default=[],
                   help="synthetic dataset folders (python -m scenes.synthetic DIR --seed N, N in 1-999)")
    t.add_argument("--out", type=Path, required=True, help="run folder (train.log, split.json, *.pt)")
    t.add_argument("--minutes", type=float, default=80.0, help="training-time budget (LR schedule ends there)")
    t.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: time only)")
    t.add_argument("--batch", type=int, default=6)
    t.add_argument("--crop", type=int, default=448)
    t.add_argument("--init", type=Path, default=DEFAULT_INIT, help="the zoo's ADE20K ONNX model to start from")
    t.add_argument("--output-stride", type=int, default=16, choices=(8, 16),
                   help="8 as the zoo trained it; 16 halves the cost of the last blocks")
    t.add_argument("--lr", type=float, default=3e-4, help="learning rate of the pretrained layers")
    t.add_argument("--head-lr-scale", type=float, default=10.0, help="the classifier's rate, times --lr")
    t.add_argument("--focus-share", type=float, default=0.3,
                   help="share of crops centred on a window or door pixel (crop_origin)")
    t.add_argument("--weight-decay", type=float, default=1e-4)
    t.add_argument("--weight-power", type=float, default=0.5, help="class weight = frequency^-power")
    t.add_argument("--dice-weight", type=float, default=1.0,
                   help="weight of the soft Dice loss added to the cross-entropy (0: cross-entropy only)")
    t.add_argument("--synthetic-share", type=float, default=0.12, help="share of samples from synthetic")
    t.add_argument("--cmp", type=Path, default=DEFAULT_CMP, help="CMP Facade base folder (default ../shared/...)")
    t.add_argument("--cmp-share", type=float, default=0.3, help="share of samples from CMP Facade (0: none)")
    t.add_argument("--artdeco", type=Path, default=DEFAULT_ARTDECO, help="Paris Art-Deco folder (default ../shared/...)")
    t.add_argument("--artdeco-share", type=float, default=0.12, help="share of samples from Paris Art-Deco (0: none)")
    t.add_argument("--val-minutes", type=float, default=4.0, help="validate and checkpoint this often")
    t.add_argument("--log-every", type=int, default=20)
    t.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--bf16", action="store_true", help="bf16 autocast (slower than fp32 for this network here)")
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    e = sub.add_parser("export", help="export a checkpoint to ONNX and check it against torch")
    e.add_argument("--checkpoint", type=Path, required=True)
    e.add_argument("--out", type=Path, default=REPO_ROOT / "models" / "facade-deeplab.onnx")
    e.add_argument("--opset", type=int, default=17)
    e.add_argument("--data", type=Path, default=DEFAULT_LMF, help="real images for the check")
    e.add_argument("--check-images", type=int, default=20)
    e.add_argument("--no-calibrate", dest="calibrate", action="store_false",
                   help="skip the per-class logit offsets fitted on the validation images")
    e.add_argument("--offsets", type=class_offset, nargs="*", default=[], metavar="CLASS=VALUE",
                   help="fold these logit offsets into the classifier instead of fitting any (window=-0.5)")
    args = parser.parse_args(argv)
    return train(args) if args.command == "train" else export(args)


if __name__ == "__main__":
    sys.exit(main())
