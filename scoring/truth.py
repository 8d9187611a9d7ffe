"""What a dataset knows of the truth, read once for every scorer: the ground-truth cameras
(`gt/sparse`), the labelled surface points (`gt/points.ply`) and the scene's description
(`gt/scene.json`: box, units), with the object's size and the taus it sets (`scoring.clouds`)."""
from __future__ import annotations

import functools

import numpy as np

from data.classes import NUM_CLASSES
from data.dataset import Dataset
from data.io import read_json
from data.ply import ply_xyz, read_ply
from scoring.clouds import METRIC_TAUS_M, TAU_FRACTION, TAU_FRACTIONS, class_borders, object_size


class GroundTruth:
    """What a dataset knows of the truth: cameras, labelled surface points, the scene's box."""

    def __init__(self, dataset: Dataset, warnings: list[str] | None = None):
        """Ground truth that cannot be read is left out, and said in `warnings`: it only scores."""
        warnings = [] if warnings is None else warnings
        self.cameras = self.xyz = self.labels = None
        self.scene = {}
        try:
            self.cameras = dataset.gt_cameras()
        except Exception as err:  # any reader's error: the reconstruction must still land
            warnings.append(f"cannot read the ground-truth cameras in {dataset.gt_sparse_dir} ({err}); "
                            "pose errors are null")
        if dataset.gt_points_path.is_file():
            try:
                points = read_ply(dataset.gt_points_path)
                self.xyz, self.labels = ply_xyz(points), points.get("label")
                if self.labels is None:
                    warnings.append(f"{dataset.gt_points_path} has no 'label' vertex property: label accuracy is null")
            except Exception as err:
                warnings.append(f"cannot read the ground-truth points {dataset.gt_points_path} ({err}); "
                                "dense and label scores are null")
        if self.labels is not None and np.any((self.labels < 0) | (self.labels >= NUM_CLASSES)):
            warnings.append(f"{dataset.gt_points_path} has labels outside the class table "
                            f"(0..{NUM_CLASSES - 1}); label accuracies are null")
            self.labels = None
        scene_file = dataset.gt_scene_path
        if scene_file.is_file():
            try:
                self.scene = read_json(scene_file)
                if not isinstance(self.scene, dict):
                    raise ValueError("it must hold a JSON object")
                if "bbox_min" in self.scene:
                    box = np.array([self.scene["bbox_min"], self.scene["bbox_max"]], dtype=np.float64)
                    if box.shape != (2, 3):
                        raise ValueError("bbox_min and bbox_max must be three numbers each")
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
                warnings.append(f"cannot read {scene_file} ({err}); its box and units are not used")
                self.scene = {}
        self.size = object_size(self.xyz, self.labels) if self.xyz is not None else None

    @functools.cached_property
    def borders(self) -> np.ndarray:
        """Which labelled ground-truth points lie within tau of another class (`class_borders`)."""
        return class_borders(self.xyz, self.labels, self.tau)

    @property
    def tau(self) -> float | None:
        """The contract's tau: 1 % of the object's size."""
        return TAU_FRACTION * self.size if self.size else None

    def taus(self) -> list[tuple[float, str]]:
        """Every tau scored, with what it is: shares of the object's size, and fixed lengths
        where the scene is metric (gt/scene.json "units": "metre")."""
        if not self.size:
            return []
        taus = [(f * self.size, f"{100 * f:g} % of the object's size") for f in TAU_FRACTIONS]
        if self.scene.get("units") == "metre":
            taus += [(t, f"{t:g} m") for t in METRIC_TAUS_M]
        return taus
