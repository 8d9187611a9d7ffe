"""Segment's core: run an ONNX semantic-segmentation model and map its classes to ours.

A model is described by a small JSON file (`models/<name>.json`, see `models/README.md`) read into
`ModelConfig`; `OnnxSegmenter` runs it with onnxruntime on the CPU.

How a prediction is made (`OnnxSegmenter.probabilities`):
1. The RGB image goes to the model's input as a whole (`resize_mode: "resize"`: scaled to the
   fixed input size, keeping its aspect ratio and padding with the mean colour, or stretched when
   `keep_aspect` is false; a model of any input size gets the image as it is, padded to a multiple
   of `size_divisor`) or in overlapping tiles at its own resolution (`"tile"`).
2. The model's logits are reduced to one logit per class of ours: the log-sum-exp of the logits of
   the model classes mapped to it (a model whose classes are ours one to one keeps its logits).
   The softmax of these is exactly the summed probability of those model classes, and 8 channels
   instead of (say) 151 keep upsampling and blending cheap (a 1024-px image would need ~0.5 GB for
   the full logits). Measured on 1024-px photos, labels agree with upsampling all 151 logits first
   on 99.99 % of pixels.
3. These class logits are soft-maxed on the model's output grid and quantised to 1/255, and the
   probabilities upsampled bilinearly to the image size (`ClassProbabilities`; tiles: their logits
   blended at full size with weights that ramp down over the overlap); the label is the most
   probable class of ours and the confidence its probability.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from data.classes import CLASS_ID, CLASS_NAMES, NUM_CLASSES
from data.io import InputError
from tasks.cache import file_digest

REPO_ROOT = Path(__file__).resolve().parents[2]
MODELS_DIR = REPO_ROOT / "models"

LAYOUTS = ("NHWC", "NCHW")
RESIZE_MODES = ("resize", "tile")


def available_models(models_dir: Path = MODELS_DIR) -> list[str]:
    """Names of the model configs shipped in `models/` (usable as --segmenter NAME): the JSON files
    there that name an ONNX file (not, say, a model's pinned training splits)."""
    names = []
    for path in sorted(Path(models_dir).glob("*.json")):
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(config, dict) and "onnx_path" in config:
            names.append(path.stem)
    return names


def _class_id(value, source, what: str) -> int:
    """One of our class ids from a name ("building") or an id (1)."""
    if isinstance(value, str) and not value.isdigit():
        if value not in CLASS_ID:
            raise InputError(f"model config {source}: {what} {value!r} is not a class; valid classes: "
                             f"{', '.join(CLASS_NAMES)}")
        return CLASS_ID[value]
    try:
        cid = int(value)
    except (TypeError, ValueError):
        raise InputError(f"model config {source}: {what} {value!r} is neither a class name nor an id") from None
    if not 0 <= cid < NUM_CLASSES:
        raise InputError(f"model config {source}: {what} {cid} is out of range 0..{NUM_CLASSES - 1}")
    return cid


@dataclass(frozen=True)
class ModelConfig:
    """What it takes to run one segmentation model and read its output as our classes.

    Input normalisation: x_model = (rgb / 255 - mean) / std, per RGB channel.
    `class_map` maps model class ids to ours; model classes not in it become `default_class`.
    """

    name: str
    onnx_path: Path
    input_name: str
    output_name: str
    layout: str = "NHWC"                       # input layout
    output_layout: str = "NHWC"
    input_size: tuple[int, int] | None = None  # fixed (h, w) of the model input, None: any size
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    class_map: dict[int, int] = field(default_factory=dict)
    default_class: int = CLASS_ID["obstacle"]
    num_classes: int | None = None             # model output channels; None: taken from the model
    resize_mode: str = "resize"                # "resize" or "tile"
    keep_aspect: bool = True                   # resize mode: pad to keep the aspect ratio
    tile_overlap: int = 128                    # tile mode: pixels shared by neighbouring tiles
    size_divisor: int = 1                      # any-size models: pad the input to a multiple of this
    config_path: Path | None = field(default=None, compare=False)

    @classmethod
    def load(cls, name_or_path: str | os.PathLike) -> "ModelConfig":
        """A config from a .json path, or by name from `<repo>/models/<name>.json`."""
        text = str(name_or_path)
        candidate = Path(text).expanduser()
        looks_like_path = text.endswith(".json") or "/" in text or os.sep in text
        path = candidate if looks_like_path or candidate.is_file() else MODELS_DIR / f"{text}.json"
        if path.suffix.lower() == ".onnx":
            raise InputError(f"{path} is a model file; pass the model's .json config instead (it names the ONNX file, "
                             "its input and its classes), e.g. --segmenter models/facade-deeplab.json")
        if not path.is_file():
            names = available_models()
            raise InputError(f"no model config {path}: pass --segmenter gt, one of the shipped models "
                             f"({', '.join(names) if names else 'none found'} in {MODELS_DIR}), "
                             "or the path of a model config .json")
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
            raise InputError(f"model config {path} is not readable JSON ({error}); fix the file") from None
        if not isinstance(data, dict):
            raise InputError(f"model config {path} must hold a JSON object")
        return cls.from_dict(data, path)

    @classmethod
    def from_dict(cls, data: dict, source: Path) -> "ModelConfig":
        """Parse the JSON form (see models/README.md); relative paths are relative to `source`'s folder."""
        source = Path(source).resolve()
        missing = [k for k in ("onnx_path", "input_name", "output_name", "class_map") if k not in data]
        if missing:
            raise InputError(f"model config {source} lacks {', '.join(missing)}; see {MODELS_DIR / 'README.md'}")
        onnx_path = (source.parent / Path(data["onnx_path"]).expanduser()).resolve()
        if not onnx_path.is_file():
            raise InputError(f"model config {source} names the ONNX file {onnx_path}, which does not exist: "
                             f"put the model there or fix onnx_path (relative to {source.parent})")
        layout = str(data.get("layout", "NHWC")).upper()
        output_layout = str(data.get("output_layout", layout)).upper()
        for key, value in (("layout", layout), ("output_layout", output_layout)):
            if value not in LAYOUTS:
                raise InputError(f"model config {source}: {key} {value!r} must be one of {', '.join(LAYOUTS)}")
        resize_mode = str(data.get("resize_mode", "resize"))
        if resize_mode not in RESIZE_MODES:
            raise InputError(f"model config {source}: resize_mode {resize_mode!r} must be one of "
                             f"{', '.join(RESIZE_MODES)}")
        input_size = data.get("input_size")
        if input_size is not None:
            if (not isinstance(input_size, (list, tuple)) or len(input_size) != 2
                    or not all(isinstance(v, int) and v > 0 for v in input_size)):
                raise InputError(f"model config {source}: input_size must be [height, width] or null")
            input_size = (int(input_size[0]), int(input_size[1]))
        if resize_mode == "tile" and input_size is None:
            raise InputError(f"model config {source}: resize_mode \"tile\" needs a fixed input_size")
        mean, std = data.get("mean", [0.0, 0.0, 0.0]), data.get("std", [1.0, 1.0, 1.0])
        if len(mean) != 3 or len(std) != 3 or any(float(s) == 0 for s in std):
            raise InputError(f"model config {source}: mean and std must be 3 numbers each, std non-zero")
        class_map = cls._parse_class_map(data["class_map"], source)
        num_classes = data.get("num_classes")
        if num_classes is not None and class_map and max(class_map) >= int(num_classes):
            raise InputError(f"model config {source}: class_map names model class {max(class_map)} "
                             f"but num_classes is {num_classes}")
        return cls(
            name=str(data.get("name", source.stem)),
            onnx_path=onnx_path,
            input_name=str(data["input_name"]),
            output_name=str(data["output_name"]),
            layout=layout,
            output_layout=output_layout,
            input_size=input_size,
            mean=tuple(float(v) for v in mean),
            std=tuple(float(v) for v in std),
            class_map=class_map,
            default_class=_class_id(data.get("default_class", "obstacle"), source, "default_class"),
            num_classes=None if num_classes is None else int(num_classes),
            resize_mode=resize_mode,
            keep_aspect=bool(data.get("keep_aspect", True)),
            tile_overlap=int(data.get("tile_overlap", 128)),
            size_divisor=max(1, int(data.get("size_divisor", 1))),
            config_path=source,
        )

    @staticmethod
    def _parse_class_map(raw, source) -> dict[int, int]:
        """JSON form: {"<our class name>": [model ids...]}; also {"<model id>": <our name or id>}."""
        if not isinstance(raw, dict):
            raise InputError(f"model config {source}: class_map must be an object "
                             '{"<our class>": [model class ids]}')
        class_map: dict[int, int] = {}
        for key, value in raw.items():
            if isinstance(value, list):
                ours, model_ids = _class_id(key, source, "class"), value
            else:
                ours, model_ids = _class_id(value, source, f"class of model id {key}"), [key]
            for model_id in model_ids:
                try:
                    mid = int(model_id)
                except (TypeError, ValueError):
                    raise InputError(f"model config {source}: model class id {model_id!r} is not an integer") from None
                if mid < 0:
                    raise InputError(f"model config {source}: model class id {mid} is negative")
                if mid in class_map and class_map[mid] != ours:
                    raise InputError(f"model config {source}: model class {mid} is mapped to both "
                                     f"{CLASS_NAMES[class_map[mid]]} and {CLASS_NAMES[ours]}")
                class_map[mid] = ours
        return class_map

    def to_dict(self) -> dict:
        """JSON-ready description (for stage.json)."""
        out = asdict(self)
        out["onnx_path"] = str(self.onnx_path)
        out["config_path"] = None if self.config_path is None else str(self.config_path)
        out["class_map"] = {str(k): v for k, v in sorted(self.class_map.items())}
        return out

    def digest(self) -> str:
        """sha256 of the settings and the ONNX file's bytes: changes when either does."""
        settings = self.to_dict()
        settings.pop("config_path")
        settings.pop("onnx_path")
        h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
        h.update(file_digest(self.onnx_path).encode())
        return h.hexdigest()


def default_threads() -> int:
    """Intra-op threads: the CPUs this process may use, at most 8 (more rarely helps these models)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    return max(1, min(8, cpus))


def _positions(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles covering [0, length) with at least `overlap` shared pixels."""
    if length <= tile:
        return [0]
    step = max(1, tile - overlap)
    count = int(np.ceil((length - tile) / step)) + 1
    return [int(round(v)) for v in np.linspace(0, length - tile, count)]


def _ramp(length: int, overlap: int) -> np.ndarray:
    """1-D blending weight: 1 inside, falling linearly towards both ends over `overlap` pixels."""
    ramp = max(1.0, overlap / 2.0)
    i = np.arange(length, dtype=np.float32) + 0.5
    return np.clip(np.minimum(i, length - i) / ramp, 1e-3, 1.0)


@dataclass(frozen=True, eq=False)
class ClassReduction:
    """How a model's `channels` output classes become logits of ours: `class_ids` (ascending) the
    classes of ours it can produce, `membership` (channels, K) the model classes each one sums,
    `one_to_one` the model class of each of ours where they map one to one, else None."""
    channels: int
    class_ids: np.ndarray
    membership: np.ndarray
    one_to_one: np.ndarray | None

    @classmethod
    def of(cls, config: ModelConfig, channels: int) -> "ClassReduction":
        ours = np.array([config.class_map.get(c, config.default_class) for c in range(channels)])
        class_ids = np.unique(ours).astype(np.uint8)
        one_to_one = np.argsort(ours, kind="stable") if len(class_ids) == channels else None
        return cls(channels, class_ids, (ours[:, None] == class_ids[None, :]).astype(np.float32), one_to_one)

    def __call__(self, logits: np.ndarray) -> np.ndarray:
        """(h, w, channels) model logits -> (h, w, K) logits of our classes: the log-sum-exp of
        each one's members (`logits`, a fresh model output, is overwritten), or where the classes
        map one to one the logits themselves, gathered (the log-sum-exp of one member, without its
        floor at 1e-30 of the top class's probability)."""
        if self.one_to_one is not None:
            return logits[..., self.one_to_one]
        top = logits.max(axis=2, keepdims=True)
        np.subtract(logits, top, out=logits)
        np.exp(logits, out=logits)
        sums = np.matmul(logits, self.membership)
        np.maximum(sums, 1e-30, out=sums)
        np.log(sums, out=sums)
        sums += top
        return sums


# classes kept together, four to an (h, w, 4) uint8 image: resized as one and stored as one PNG
CLASSES_PER_GROUP = 4
assert NUM_CLASSES % CLASSES_PER_GROUP == 0, "the class table fills whole groups"


class ClassProbabilities:
    """Each pixel's probability of every class a model can produce, quantised to 1/255 (the fusion
    of many views needs no more), with the most probable class (`labels`, uint8; the first of
    equals) and its probability (`confidence`, float32; 0 and the first class where the logits are
    not numbers).

    The softmax is taken on the grid of the logits given (a whole-image model's output, cropped to
    the image) and quantised there: `groups` hold our whole class table's grid planes (0 for the
    classes the model cannot produce), `CLASSES_PER_GROUP` to an (h, w, 4) uint8 image, which is
    what Segment stores. `planes` (plane k: our class `class_ids[k]`, ascending) are those groups
    resized to the image (`upsample_probabilities`) exactly as Segment's reader resizes them, so
    the labels are the argmax of what the reader gives. Softmax, argmax and bilinear resizing of
    float planes at the full size of a 1600-px photo took 0.11 s per image, most of Segment's work
    after the network; on the model's 512 x 341 grid, with the resizing in uint8, 0.02 s. Labels
    agree with the argmax of the resized float logits on 99.98 % of Herz-Jesu's pixels (the rest:
    near-equal classes at borders)."""

    def __init__(self, logits: np.ndarray, class_ids: np.ndarray, image_hw: Sequence[int] | None = None):
        """The softmax of (K, h, w) float32 logit planes of our classes `class_ids` (overwritten),
        resized to `image_hw` (default: the planes' own size)."""
        top = logits.max(axis=0)
        total = np.zeros_like(top)
        for plane in logits:
            cv2.subtract(plane, top, dst=plane)  # exp(l - top): no overflow
            cv2.exp(plane, dst=plane)
            cv2.add(total, plane, dst=total)
        inverse = np.reciprocal(total)
        for plane in logits:
            cv2.multiply(plane, inverse, dst=plane)
            cv2.patchNaNs(plane, 0.0)  # logits that are not numbers: no class
        self.class_ids = np.asarray(class_ids, np.uint8)
        grid = dict(zip(self.class_ids.tolist(), (cv2.convertScaleAbs(plane, alpha=255.0) for plane in logits)))
        table = [grid.get(c, np.zeros(top.shape, np.uint8)) for c in range(NUM_CLASSES)]
        self.groups = [cv2.merge(table[k:k + CLASSES_PER_GROUP]) for k in range(0, NUM_CLASSES, CLASSES_PER_GROUP)]
        image_hw = tuple(image_hw) if image_hw is not None else top.shape
        resized = [plane for group in self.groups for plane in cv2.split(upsample_probabilities(group, image_hw))]
        self.planes = [resized[c] for c in self.class_ids]
        top_probability = self.planes[0].copy()
        for plane in self.planes[1:]:
            cv2.max(top_probability, plane, dst=top_probability)
        self.labels = np.full(top_probability.shape, self.class_ids[0], np.uint8)
        for plane, class_id in zip(reversed(self.planes), self.class_ids[::-1]):  # the first most probable class last
            self.labels[plane == top_probability] = class_id
        self.confidence = top_probability.astype(np.float32) / np.float32(255)


def upsample_probabilities(group: np.ndarray, image_hw: Sequence[int]) -> np.ndarray:
    """An (h, w, CLASSES_PER_GROUP) uint8 group of quantised probabilities resized bilinearly to
    `image_hw` (OpenCV's fixed-point resize: the same bytes wherever it runs)."""
    if group.shape[:2] == tuple(image_hw):
        return group
    return cv2.resize(group, (int(image_hw[1]), int(image_hw[0])), interpolation=cv2.INTER_LINEAR)


class OnnxSegmenter:
    """Runs a `ModelConfig`'s model on RGB images and returns label maps in our class ids."""

    def __init__(self, config: ModelConfig, threads: int | None = None):
        import onnxruntime as ort

        self.config = config
        model = Path(config.onnx_path)
        where = f" (config {config.config_path})" if config.config_path else ""
        if not model.is_file():
            raise InputError(f"ONNX model {model}{where} does not exist: put the model there or fix onnx_path")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or default_threads()
        options.inter_op_num_threads = 1
        # idle threads sleep instead of spinning: with two images in flight, each network on two
        # threads, the spinning threads took the cores from the other image (Herz-Jesu's 8 photos on
        # 2 CPUs: 2.0-2.3 s -> 1.8-2.05 s; one image at a time is as fast either way)
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        options.log_severity_level = 3  # converted models warn about unused initializers
        try:
            self.session = ort.InferenceSession(str(model), sess_options=options,
                                                providers=["CPUExecutionProvider"])
        except Exception as error:  # onnxruntime raises its own exception types
            raise InputError(f"cannot load ONNX model {model}{where}: {error}; replace it with a valid "
                             "ONNX file") from None
        self.input_size, num_classes, self.batch_dim = self._validate(model, where)
        self._reduction_lock = threading.Lock()  # two images in flight may find a model's output size at once
        self._reduction = ClassReduction.of(config, num_classes) if num_classes else None

    # -- validation ---------------------------------------------------------------------------
    def _validate(self, model: Path, where: str):
        cfg = self.config
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if cfg.input_name not in inputs or len(inputs) != 1:
            raise InputError(f"ONNX model {model} has inputs {sorted(inputs)} but its config{where} expects "
                             f"the single input {cfg.input_name!r}: a different model, or fix input_name")
        if cfg.output_name not in outputs:
            raise InputError(f"ONNX model {model} has outputs {sorted(outputs)} but its config{where} expects "
                             f"{cfg.output_name!r}: a model with the wrong outputs; use the right model or "
                             "fix output_name")
        inp, out = inputs[cfg.input_name], outputs[cfg.output_name]
        if inp.type != "tensor(float)":
            raise InputError(f"ONNX model {model}: input {inp.name!r} is {inp.type}; only float32 "
                             "image inputs are supported")
        if len(inp.shape) != 4 or len(out.shape) != 4:
            raise InputError(f"ONNX model {model}: input {inp.name!r} has shape {inp.shape} and output "
                             f"{out.name!r} {out.shape}; both must be rank 4 ({cfg.layout} / {cfg.output_layout}) "
                             "- a model with the wrong outputs, or fix layout in its config" + where)
        h_dim, w_dim, c_dim = (1, 2, 3) if cfg.layout == "NHWC" else (2, 3, 1)
        channels = inp.shape[c_dim]
        if isinstance(channels, int) and channels != 3:
            raise InputError(f"ONNX model {model}: input {inp.name!r} {inp.shape} has {channels} channels "
                             f"where {cfg.layout} expects 3 (RGB): fix layout in its config{where}")
        static = [inp.shape[h_dim], inp.shape[w_dim]]
        static_size = tuple(static) if all(isinstance(v, int) and v > 0 for v in static) else None
        input_size = cfg.input_size
        if static_size is not None:
            if input_size is not None and tuple(input_size) != static_size:
                raise InputError(f"ONNX model {model} takes {static_size[0]}x{static_size[1]} (h x w) input "
                                 f"but its config{where} says input_size {list(input_size)}: fix input_size")
            input_size = static_size
        out_c = out.shape[3] if cfg.output_layout == "NHWC" else out.shape[1]
        num_classes = out_c if isinstance(out_c, int) and out_c > 0 else cfg.num_classes
        if cfg.num_classes is not None and num_classes != cfg.num_classes:
            raise InputError(f"ONNX model {model}: output {out.name!r} {out.shape} has {num_classes} classes "
                             f"but its config{where} says num_classes {cfg.num_classes}: a model with the "
                             "wrong outputs, or fix num_classes / output_layout")
        if num_classes is not None and cfg.class_map and max(cfg.class_map) >= num_classes:
            raise InputError(f"ONNX model {model}: output {out.name!r} has {num_classes} classes but its "
                             f"config{where} maps model class {max(cfg.class_map)}: a model with the wrong "
                             "outputs, or fix class_map")
        batch = inp.shape[0]
        batch_dim = batch if isinstance(batch, int) and batch > 0 else None  # None: any batch size
        return input_size, num_classes, batch_dim

    # -- prediction ---------------------------------------------------------------------------
    def predict(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels uint8 HxW in our class ids, confidence float32 HxW in [0, 1]) for an RGB image."""
        probabilities = self.probabilities(rgb)
        return probabilities.labels, probabilities.confidence

    def predict_batch(self, images: Iterable[np.ndarray], batch_size: int = 4
                      ) -> list[tuple[np.ndarray, np.ndarray]]:
        """`predict` for several images (see `probabilities_batch`)."""
        return [(p.labels, p.confidence) for p in self.probabilities_batch(images, batch_size)]

    def probabilities(self, rgb: np.ndarray) -> ClassProbabilities:
        """Each class's probability per pixel of an RGB image, with its labels and confidence."""
        return self.probabilities_batch([rgb])[0]

    def probabilities_batch(self, images: Iterable[np.ndarray], batch_size: int = 4) -> list[ClassProbabilities]:
        """`probabilities` for several images; whole-image inputs of one size run as batches where
        the model's batch dimension allows it (tiles and any-size inputs run one by one)."""
        images = [self._check_image(im) for im in images]
        if self.config.resize_mode == "tile":
            return [self._predict_tiled(im) for im in images]
        results: list = [None] * len(images)
        prepared = [self._prepare_whole(im) for im in images]
        step = batch_size if self.batch_dim is None and self.input_size is not None else 1
        for start in range(0, len(images), step):
            chunk = prepared[start:start + step]
            logits, reduction = self._run(np.stack([c[0] for c in chunk]))
            for k, (_, valid) in enumerate(chunk):
                im = images[start + k]
                class_logits = self._class_logits(logits[k], reduction, chunk[k][0].shape[:2], valid)
                results[start + k] = ClassProbabilities(class_logits, reduction.class_ids, im.shape[:2])
        return results

    @staticmethod
    def _check_image(rgb) -> np.ndarray:
        rgb = np.asarray(rgb)
        if rgb.ndim == 2:
            rgb = np.repeat(rgb[..., None], 3, axis=2)
        if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
            raise ValueError(f"expected an RGB image (h, w, 3), got shape {rgb.shape}")
        if rgb.dtype != np.uint8:
            raise ValueError(f"expected an 8-bit RGB image, got {rgb.dtype}")
        return rgb[..., :3]

    def _normalise(self, rgb: np.ndarray) -> np.ndarray:
        scale = 1.0 / (255.0 * np.asarray(self.config.std, np.float32))
        offset = -np.asarray(self.config.mean, np.float32) / np.asarray(self.config.std, np.float32)
        return rgb.astype(np.float32) * scale + offset

    def _prepare_whole(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """Model-space HWC canvas for the whole image, and the (h, w) of it the image covers."""
        h, w = rgb.shape[:2]
        if self.input_size is None:
            d = self.config.size_divisor
            canvas_hw = (-(-h // d) * d, -(-w // d) * d)
            resized = rgb
        elif self.config.keep_aspect:
            canvas_hw = self.input_size
            s = min(canvas_hw[0] / h, canvas_hw[1] / w)
            size = (min(canvas_hw[1], max(1, round(w * s))), min(canvas_hw[0], max(1, round(h * s))))
            resized = self._resize(rgb, size)
        else:
            canvas_hw = self.input_size
            resized = self._resize(rgb, (canvas_hw[1], canvas_hw[0]))
        canvas = np.zeros((*canvas_hw, 3), np.float32)  # 0 = the mean colour in model space
        canvas[:resized.shape[0], :resized.shape[1]] = self._normalise(resized)
        return canvas, resized.shape[:2]

    @staticmethod
    def _resize(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        if (rgb.shape[1], rgb.shape[0]) == tuple(size):
            return rgb
        shrink = size[0] < rgb.shape[1] or size[1] < rgb.shape[0]
        return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)

    def _run(self, batch_hwc: np.ndarray) -> tuple[np.ndarray, ClassReduction]:
        """Model logits as (n, h, w, C) float32 for an (n, h, w, 3) model-space batch, and the
        class reduction for C classes (a model of any output size: built by the first image)."""
        x = batch_hwc if self.config.layout == "NHWC" else batch_hwc.transpose(0, 3, 1, 2)
        (out,) = self.session.run([self.config.output_name], {self.config.input_name: np.ascontiguousarray(x)})
        out = np.asarray(out, dtype=np.float32)
        if out.ndim != 4:
            raise InputError(f"ONNX model {self.config.onnx_path} returned output of shape {out.shape}; "
                             "expected rank 4: a model with the wrong outputs")
        if self.config.output_layout == "NCHW":
            out = np.ascontiguousarray(out.transpose(0, 2, 3, 1))
        with self._reduction_lock:
            return out, self._checked_reduction(out.shape[3])

    def _checked_reduction(self, channels: int) -> ClassReduction:
        """The class reduction for a model output of `channels` classes, built once (under the lock)."""
        if self._reduction is None or channels != self._reduction.channels:
            if self.config.num_classes is not None and channels != self.config.num_classes:
                raise InputError(f"ONNX model {self.config.onnx_path} returned {channels} classes but its "
                                 f"config says num_classes {self.config.num_classes}: a model with the wrong outputs")
            if self.config.class_map and max(self.config.class_map) >= channels:
                raise InputError(f"ONNX model {self.config.onnx_path} returned {channels} classes but its "
                                 f"config maps model class {max(self.config.class_map)}: a model with the "
                                 "wrong outputs, or fix class_map")
            self._reduction = ClassReduction.of(self.config, channels)
        return self._reduction

    @staticmethod
    def _class_logits(logits: np.ndarray, reduction: ClassReduction, canvas_hw, valid_hw,
                      image_hw: Sequence[int] | None = None) -> np.ndarray:
        """(K, h, w) logit planes of our classes for the image: the part of the model output that
        covers the image (its top-left `valid_hw` of the input `canvas_hw`), reduced, on the model's
        grid or resized bilinearly to `image_hw` (a tile's, blended at full size)."""
        oh, ow = logits.shape[:2]
        vh = max(1, min(oh, round(valid_hw[0] * oh / canvas_hw[0])))
        vw = max(1, min(ow, round(valid_hw[1] * ow / canvas_hw[1])))
        planes = np.ascontiguousarray(reduction(logits[:vh, :vw]).transpose(2, 0, 1))
        if image_hw is None or (vh, vw) == tuple(image_hw):
            return planes
        return _resize_planes(planes, image_hw)

    def _predict_tiled(self, rgb: np.ndarray) -> ClassProbabilities:
        th, tw = self.input_size
        h, w = rgb.shape[:2]
        overlap = self.config.tile_overlap
        ys, xs = _positions(h, th, overlap), _positions(w, tw, overlap)
        normalised = self._normalise(rgb)
        accum = weight_sum = None
        for y in ys:
            for x in xs:
                piece = normalised[y:y + th, x:x + tw]
                canvas = np.zeros((th, tw, 3), np.float32)
                canvas[:piece.shape[0], :piece.shape[1]] = piece
                logits, reduction = self._run(canvas[None])
                tile = self._class_logits(logits[0], reduction, (th, tw), piece.shape[:2], piece.shape[:2])
                if accum is None:
                    accum = np.zeros((tile.shape[0], h, w), np.float32)
                    weight_sum = np.zeros((h, w), np.float32)
                weight = (_ramp(th, overlap)[:piece.shape[0], None] * _ramp(tw, overlap)[None, :piece.shape[1]])
                accum[:, y:y + th, x:x + tw] += tile * weight
                weight_sum[y:y + th, x:x + tw] += weight
        return ClassProbabilities(np.divide(accum, weight_sum, out=accum), reduction.class_ids)


def _resize_planes(planes: np.ndarray, image_hw: Sequence[int]) -> np.ndarray:
    """Bilinear resize of (K, h, w) float32 planes to (K, H, W)."""
    size = (int(image_hw[1]), int(image_hw[0]))
    out = np.empty((len(planes), size[1], size[0]), np.float32)
    for plane, resized in zip(planes, out):  # float32 planes, so OpenCV writes into `resized` itself
        cv2.resize(plane, size, dst=resized, interpolation=cv2.INTER_LINEAR)
    return out
