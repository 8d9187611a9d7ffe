"""MVS stage: a dense point cloud, masked, label-aware and fused, from a backend chosen by name.

The pure core is `tasks.mvs.core.run_mvs` (view selection, the backend's depth maps, fusion);
this module holds the thin Luigi task and the reader of its folder. A backend's settings are
Luigi parameters of this task (each backend's `PARAMETERS`); only the chosen backend's settings
reach the id, so changing another backend's setting reruns nothing. The code of every backend is
in the id (the task declares their parameters, so it imports them all).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import luigi
from luigi.util import inherits

from data.io import InputError, read_json, write_json
from data.ply import write_ply
from tasks.base import Stage
from tasks.cache import RESULT_LIBRARIES
from tasks.ingest import Ingest, IngestedImages
from tasks.mask import Mask, MaskSet
from tasks.mvs.backends import BACKENDS, DEFAULT_BACKEND, backend
from tasks.mvs.backends.patchmatch_cuda import PatchMatchSettings
from tasks.mvs.backends.sgbm import SGBMSettings
from tasks.mvs.core import MVSParams, run_mvs
from tasks.mvs.fusion import FUSION_METHODS, FusionSettings
from tasks.mvs.views import ViewSelection
from tasks.params import at_least, checked
from tasks.segment import Segment, SegmentedImages
from tasks.sfm import SfM, SparseModel

DENSE_PLY, MVS_STATS = "dense.ply", "mvs.json"


def backend_problem(name: str) -> str | None:
    """Why a backend cannot be chosen here (unknown, or not runnable on this machine), or None."""
    try:
        backend(name).check()
    except (ValueError, InputError) as err:
        return str(err)
    return None


class DenseResult:
    """Read access to an MVS folder: the dense cloud (PLY) and the stage's statistics."""

    def __init__(self, mvs_dir: Path):
        self.dir = Path(mvs_dir)

    @property
    def ply_path(self) -> Path:
        return self.dir / DENSE_PLY

    def stats(self) -> dict:
        return read_json(self.dir / MVS_STATS)


@inherits(SfM, Mask)
class MVS(Stage):
    """A dense point cloud: depth maps from the chosen backend, masked, label-checked, fused."""
    stage = "mvs"
    publishes = {"dense_ply": DENSE_PLY}
    reads_upstream_params = ("semantic",)
    libraries = RESULT_LIBRARIES + ("pycolmap-cuda12",)  # the CUDA build replaces pycolmap's package
    mvs_backend = checked(luigi.Parameter, "mvs_backend", DEFAULT_BACKEND, backend_problem, "sgbm",
                          description=f"depth backend: {', '.join(BACKENDS)}")
    mvs_neighbours = checked(luigi.IntParameter, "mvs_neighbours", ViewSelection.n_neighbours, at_least(1), "4",
                             description="neighbour views per depth map")
    mvs_image_size = checked(luigi.IntParameter, "mvs_image_size", MVSParams.max_image_size, at_least(0), "1024",
                             description="longest image side for dense stereo (0: as ingested)")
    mvs_label_check = checked(luigi.BoolParameter, "mvs_label_check", SGBMSettings.label_check, example="false",
                              parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                              description="reject depths whose labels disagree between views")
    mvs_min_views = checked(luigi.IntParameter, "mvs_min_views", FusionSettings.min_views, at_least(1), "3",
                            description="views (the source included) that must agree on a dense point")
    mvs_fusion = checked(luigi.ChoiceParameter, "mvs_fusion", FusionSettings.method, choices=FUSION_METHODS,
                         example="own", description="fusion: our own ('own') or pycolmap's stereo_fusion ('colmap')")
    # the "sgbm" backend's settings
    mvs_sgbm_block_size = checked(luigi.IntParameter, "mvs_sgbm_block_size", SGBMSettings.block_size, at_least(1),
                                  "5", description="sgbm: matching block size (odd, px)")
    mvs_consistent_pairs = checked(luigi.IntParameter, "mvs_consistent_pairs", SGBMSettings.min_consistent_pairs,
                                   at_least(1), "2", description="sgbm: neighbour pairs that must agree on a depth")
    # the "patchmatch-cuda" backend's settings
    mvs_patchmatch_window_radius = checked(luigi.IntParameter, "mvs_patchmatch_window_radius",
                                           PatchMatchSettings.window_radius, at_least(1), "5",
                                           description="patchmatch-cuda: window radius (px)")
    mvs_patchmatch_iterations = checked(luigi.IntParameter, "mvs_patchmatch_iterations",
                                        PatchMatchSettings.num_iterations, at_least(1), "5",
                                        description="patchmatch-cuda: PatchMatch iterations")

    def requires(self):
        return {"ingest": self.clone(Ingest), "segment": self.clone(Segment),
                "mask": self.clone(Mask), "sfm": self.clone(SfM)}

    def other_backends_params(self) -> set[str]:
        return {p for name in BACKENDS if name != self.mvs_backend for p in backend(name).PARAMETERS}

    def hashed_param_names(self) -> set[str]:
        return super().hashed_param_names() - self.other_backends_params()

    def settings(self) -> MVSParams:
        use_labels = self.semantic and self.mvs_label_check
        chosen = backend(self.mvs_backend)
        given = {field: getattr(self, param) for param, field in chosen.PARAMETERS.items()}
        depth = chosen.Settings(**given)
        if "label_check" in {f.name for f in dataclasses.fields(depth)}:
            depth = dataclasses.replace(depth, label_check=use_labels)
        return MVSParams(max_image_size=self.mvs_image_size,
                         views=ViewSelection(n_neighbours=self.mvs_neighbours),
                         backend=self.mvs_backend, depth=depth,
                         fusion=FusionSettings(method=self.mvs_fusion, min_views=self.mvs_min_views,
                                               label_check=use_labels))

    def build(self, out_dir: Path) -> dict:
        images = IngestedImages(self.input_dir("ingest"))
        segmentation = SegmentedImages(self.input_dir("segment"))
        sparse = SparseModel(self.input_dir("sfm"))
        names = sparse.cameras.names
        masks = MaskSet(self.input_dir("mask"))
        params = self.settings()
        use_labels = params.fusion.label_check
        with self.step("depth maps + fusion") as progress:
            cloud = run_mvs(sparse.cameras, [images.read(n) for n in names],
                            [masks.mask(n) for n in names],
                            [segmentation.labels(n) for n in names] if use_labels else None,
                            sparse.points_xyz, sparse.track_point_index, sparse.track_camera_index,
                            params, progress=progress)
        write_ply(out_dir / DENSE_PLY, cloud.xyz, cloud.rgb, normals=cloud.normals)
        write_json(out_dir / MVS_STATS, cloud.stats)
        return {"dense_points": len(cloud), "removed_by_mask_pct": cloud.stats.get("removed_by_mask_pct")}
