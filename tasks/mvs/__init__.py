"""MVS stage: a dense point cloud, masked, label-aware and fused, from a backend chosen by name.

The pure core is `tasks.mvs.core` (view selection, the backend's depth maps, fusion; `run_mvs`
runs them in memory); this module holds the thin Luigi task and the reader of its folder. The
depth maps are `MVSBlock` tasks, of `BLOCK_IMAGES` views that workers share where the backend
computes them view by view (sgbm), else one of every view; each writes its views' maps to
`depth_maps/`. The stage then fuses from those files, holding the views that fusion is comparing
(the `FusionSettings.max_views` that overlap a view most, and others up to `FUSION_HELD_BYTES`),
not the survey's. A backend's settings are Luigi parameters of this task (each backend's
`PARAMETERS`); only the chosen backend's settings reach the id, so changing another backend's
setting reruns nothing. The code of every backend is in the id (the task declares their
parameters, so it imports them all).
"""
from __future__ import annotations

import dataclasses
import zipfile
from pathlib import Path

import luigi
import numpy as np
from luigi.util import inherits

from data.io import InputError, atomic_path, read_json, write_json
from data.ply import write_ply
from tasks.base import log, stage_record
from tasks.blocks import BlockedStage, ImageBlock
from tasks.cache import RESULT_LIBRARIES
from tasks.ingest import Ingest, IngestedImages
from tasks.mask import Mask, MaskSet
from tasks.mvs.backends import BACKENDS, DEFAULT_BACKEND, backend
from tasks.mvs.backends.patchmatch_cuda import PatchMatchSettings
from tasks.mvs.backends.sgbm import SGBMSettings
from tasks.mvs.core import (MVSParams, ViewArrays, fuse_views, mvs_stats, per_view_backend, view_figures,
                            plan_views, scaled_view, view_depth_maps, view_neighbours)
from tasks.mvs.depth import DepthResult
from tasks.mvs.fusion import FUSION_METHODS, FusionSettings
from tasks.mvs.views import ViewSelection
from tasks.params import at_least, checked
from tasks.segment import Segment, SegmentedImages
from tasks.sfm import SfM, SparseModel, registered_views

DENSE_PLY, MVS_STATS, DEPTH_MAPS_DIR = "dense.ply", "mvs.json", "depth_maps"
# fusion holds the views it compares (at least FusionSettings.max_views + 1) and more up to this,
# so that a survey whose overlapping photos are far apart in its list reads each view fewer times
FUSION_HELD_BYTES = 1 << 30
# what fusion holds of a view, bytes a pixel: depth 4, normals 12, partner 2, colour 3, label 1
FUSION_VIEW_BYTES_PER_PIXEL = 22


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

    def depth_map(self, name: str) -> dict:
        """View `name`'s depth map (camera z, 0: none), normals and lone-pair partners (see
        `DepthResult`), at stereo resolution."""
        return read_depth_map(self.dir / DEPTH_MAPS_DIR / f"{name}.npz")


def write_depth_map(path: Path, result: DepthResult) -> None:
    """One view's depth map, normals and partners, uncompressed (fusion reads each several times)."""
    arrays = {"depth": result.depth, "normals": result.normals}
    if result.partner is not None:
        arrays["partner"] = result.partner
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def read_depth_map(path: Path) -> dict:
    """What `write_depth_map` wrote; InputError naming the folder to remove where the file is damaged."""
    try:
        with np.load(path) as arrays:
            return {"depth": arrays["depth"], "normals": arrays["normals"],
                    "partner": arrays["partner"] if "partner" in arrays.files else None}
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as err:
        raise InputError(f"depth map {path} cannot be read ({err}): the file is damaged; remove its folder "
                         f"{Path(path).parent.parent} and run again") from None


@inherits(SfM, Mask)
class MVS(BlockedStage):
    """A dense point cloud: depth maps from the chosen backend (in blocks of views where it works
    view by view), masked, label-checked, fused."""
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
                              description="reject depths whose labels disagree between views, unless more views agree "
                                          "with the other label")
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

    def block_names(self) -> list[str]:
        """The registered views, whose depth maps the blocks share out (asked for by every block
        and several times by the stage: read once per SfM folder)."""
        return list(registered_views(self.input_dir("sfm")))

    def block_size(self) -> int:
        """A block of views where the backend works view by view, else one block of them all."""
        return super().block_size() if per_view_backend(self.settings()) else len(self.block_names())

    def _sparse(self):
        sparse = SparseModel(self.input_dir("sfm"))
        return sparse.cameras, (sparse.points_xyz, sparse.track_point_index, sparse.track_camera_index)

    def _view_loader(self, cameras, with_masks: bool = True):
        """load(k): view k's image, mask (None without `with_masks`) and, with the label check,
        label map at stereo resolution."""
        images = IngestedImages(self.input_dir("ingest"))
        masks = MaskSet(self.input_dir("mask")) if with_masks else None
        segmentation = SegmentedImages(self.input_dir("segment")) if self.settings().fusion.label_check else None

        def load(k: int) -> dict:
            name = cameras.names[k]
            return scaled_view(cameras, k, images.read(name), masks.mask(name) if masks is not None else None,
                               segmentation.labels(name) if segmentation is not None else None)
        return load

    def build_block(self, names: list[str], out_dir: Path) -> dict:
        params = self.settings()
        cameras, sparse = self._sparse()
        views = [cameras.names.index(n) for n in names] if per_view_backend(params) else None
        plan = plan_views(cameras, sparse, params, views)
        # the next views read a view's neighbours again: the block's views and theirs are held
        inputs = ViewArrays(len(cameras), self._view_loader(plan.cameras))
        with self.step("depth maps") as progress:
            results = view_depth_maps(plan, views, inputs, sparse, params, progress)
        for name, result in zip(names, results):
            write_depth_map(out_dir / DEPTH_MAPS_DIR / f"{name}.npz", result)
        neighbours = view_neighbours(plan)
        return {"per_view": {name: view_figures(r.stats) for name, r in zip(names, results)},
                "neighbours": {name: neighbours[name] for name in names}}

    def combine_blocks(self, out_dir: Path, block_dirs: list[Path]) -> dict:
        params = self.settings()
        cameras, sparse = self._sparse()
        plan = plan_views(cameras, sparse, params, views=[])  # the neighbours are the blocks'
        per_view, neighbours, block_of = {}, {}, {}
        for block_dir in block_dirs:
            summary = stage_record(block_dir)["summary"]
            per_view.update(summary["per_view"])
            neighbours.update(summary["neighbours"])
            block_of.update({name: block_dir for name in summary["per_view"]})
        view_inputs = self._view_loader(plan.cameras, with_masks=False)

        def load(k: int) -> dict:  # from the block's own file (the one linked here), so that an error names it
            name, inputs = cameras.names[k], view_inputs(k)
            return {**read_depth_map(block_of[name] / DEPTH_MAPS_DIR / f"{name}.npz"), "image": inputs["image"],
                    "label": inputs["label"]}
        # fusion compares a view with the max_views that overlap it most: those and the view at least
        view_bytes = FUSION_VIEW_BYTES_PER_PIXEL * int(max(plan.cameras.widths * plan.cameras.heights))
        maps = ViewArrays(len(cameras), load, max(params.fusion.max_views + 1, FUSION_HELD_BYTES // view_bytes))
        log.info("mvs: fusing the depth maps of %d views", len(cameras))
        cloud = fuse_views(plan, maps.column("depth"), maps.column("normals"), maps.column("image"),
                           maps.column("label"), maps.column("partner"), sparse, params)
        depth_seconds = sum(stage_record(block_dir)["seconds"] for block_dir in block_dirs)
        cloud.stats = mvs_stats(plan, [per_view[n] for n in cameras.names], neighbours, cloud, params.backend,
                                depth_seconds, depth_seconds + cloud.stats["seconds"])
        write_ply(out_dir / DENSE_PLY, cloud.xyz, cloud.rgb, normals=cloud.normals)
        write_json(out_dir / MVS_STATS, cloud.stats)
        return {"dense_points": len(cloud), "removed_by_mask_pct": cloud.stats.get("removed_by_mask_pct")}


@inherits(MVS)
class MVSBlock(ImageBlock):
    stage = "mvs_block"
    stage_class = MVS


MVS.block_class = MVSBlock
