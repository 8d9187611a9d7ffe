"""LabelDiffusion stage, pure core: the fused labels spread over the dense surface, bilateral-style.

LabelTransfer gives each dense point the class probabilities its views fused; a point no view
saw has none, a point its views disputed has a tie, and an error that every view of a point made
stands. The dense-map labelling paper's future work: "diffuse the labels of different points to
nearby locations ... following ideas from bilateral filtering". Here:

1. Graph (`diffusion_graph`): each point's `neighbours` nearest points, each edge weighted by how
   alike the two points are, w = exp(-(d / (distance_scale * s))^2) * exp(-(1 - |n_i . n_j|) /
   normal_sigma) * exp(-|c_i - c_j|^2 / (2 colour_sigma^2)), with d their distance, s the cloud's
   median nearest-neighbour spacing (so the graph does not depend on the scene's units), n the
   MVS normals and c the colours. Across a real class border the surface usually bends (a
   window's reveal, the foot of a wall) or changes colour, so few labels cross it.
2. Diffusion (`diffuse_labels`): `iterations` Jacobi steps of
   Q_i <- (anchor * P_i + sum_j w_ij Q_j) / (anchor * |P_i| + sum_j w_ij), starting at Q = P, the
   fused probabilities. A point's own views weigh `anchor` against its neighbours' (an edge
   between identical points weighs 1), so a point that no view saw takes its surface's label and
   an isolated error is outvoted by its surface, while a label that a whole region holds stays.
   The result's rows sum to 1 (0 for a point that neither it nor any neighbour reached).
3. Labels: the most probable class; a tie leaves the point unlabelled and `ambiguous`, as in
   LabelTransfer.

One iteration is one sparse product (scipy.sparse, CSR) of the (N, N) graph with the (N, C)
probabilities: ~N * neighbours * C multiply-adds (bench/bench_label_transfer.py prints the
stage's seconds per million points).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import luigi
import numpy as np
import scipy.sparse
from luigi.util import inherits

from data.ply import ply_normals, ply_rgb, ply_xyz, read_ply
from scoring.clouds import neighbour_search
from tasks.base import Stage, log
from tasks.cache import RESULT_LIBRARIES
from tasks.label_transfer import (FusedLabels, LabelTransfer, TransferredLabels, fused_columns, fused_labels,
                                  labeled_cloud_publishes, summary, write_result)
from tasks.mvs import MVS, DenseResult
from tasks.params import at_least, checked, positive


@dataclass(frozen=True)
class DiffusionParams:
    """neighbours: the graph's edges per point; iterations: Jacobi steps (0: the fused labels as
    they are); anchor: weight of a point's own views against its neighbours' (module docstring);
    distance_scale: the distance weight's scale, in median spacings; normal_sigma, colour_sigma
    (RGB units, 0..255): the normal and colour weights' scales (0: that weight is not used).
    Chosen on the training seeds 7 and 3 (`MVS`'s docstring has their figures)."""
    neighbours: int = 12
    iterations: int = 20
    anchor: float = 0.1
    distance_scale: float = 3.0
    normal_sigma: float = 0.2
    colour_sigma: float = 30.0

    def __post_init__(self):
        if int(self.neighbours) != self.neighbours or self.neighbours < 1:
            raise ValueError(f"neighbours must be a positive integer, got {self.neighbours}")
        if int(self.iterations) != self.iterations or self.iterations < 0:
            raise ValueError(f"iterations must be a non-negative integer, got {self.iterations}")
        for name in ("anchor", "distance_scale", "normal_sigma", "colour_sigma"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


def diffusion_graph(xyz: np.ndarray, normals: np.ndarray | None, rgb: np.ndarray | None,
                    params: DiffusionParams = DiffusionParams()) -> scipy.sparse.csr_matrix:
    """The (N, N) float32 CSR matrix of bilateral edge weights (module docstring, step 1): row i
    holds point i's `neighbours` nearest other points (fewer in a cloud of fewer points)."""
    n = len(xyz)
    k = min(params.neighbours, n - 1)
    if k < 1:
        return scipy.sparse.csr_matrix((n, n), dtype=np.float32)
    distance, nearest = neighbour_search(xyz)(xyz, k + 1)
    distance, nearest = distance[:, 1:].astype(np.float32), nearest[:, 1:]  # each point is its own nearest
    spacing = float(np.median(distance[:, 0]))
    scale = params.distance_scale * spacing
    weight = np.exp(-np.square(distance / scale)) if scale > 0 else np.ones_like(distance)
    if normals is not None and params.normal_sigma > 0:
        unit = np.asarray(normals, np.float32)
        for column in range(k):  # column by column: an (N, k, 3) gather would be 12 x the cloud
            alike = np.abs(np.einsum("ij,ij->i", unit, unit[nearest[:, column]]))
            weight[:, column] *= np.exp((np.minimum(alike, 1.0) - 1.0) / params.normal_sigma)
    if rgb is not None and params.colour_sigma > 0:
        colour = np.asarray(rgb, np.float32)
        for column in range(k):
            difference = np.sum(np.square(colour - colour[nearest[:, column]]), axis=1)
            weight[:, column] *= np.exp(-difference / (2 * params.colour_sigma ** 2))
    return scipy.sparse.csr_matrix((weight.astype(np.float32).reshape(-1), nearest.reshape(-1),
                                    np.arange(0, n * k + 1, k)), shape=(n, n))


def diffuse_labels(probabilities: np.ndarray, views: np.ndarray, graph: scipy.sparse.csr_matrix,
                   params: DiffusionParams = DiffusionParams(), progress=None) -> FusedLabels:
    """The fused (N, C) probabilities (rows sum to 1, or 0 where no view saw the point) diffused
    over `graph` (module docstring, step 2), `progress(done, total, message)` after each step;
    `views` (views that saw each point) is carried into the result."""
    own = np.asarray(probabilities, np.float32)
    anchored = np.float32(params.anchor) * own
    current = own.copy()
    for step in range(params.iterations):
        current = graph @ current
        current += anchored
        # Dividing by the row's sum is dividing by anchor * |P_i| + sum_j w_ij |Q_j|: the same
        # where every neighbour holds probabilities, and rows still sum to 1 where a neighbour
        # holds none yet (a point no view saw, before the labels reach it); untouched rows stay 0.
        total = current.sum(axis=1, keepdims=True)
        np.divide(current, total, out=current, where=total > 0)
        if progress:
            progress(step + 1, params.iterations, f"step {step + 1}")
    return fused_labels(current.T.astype(np.float64), views)


# --- the Luigi task -------------------------------------------------------------------------

@inherits(LabelTransfer)
class LabelDiffusion(Stage):
    """The dense labels diffused over the surface (module docstring): the final labelled dense
    cloud, as PLY, table and LAS (the fused and voted labels beside them in the table).

    The LAZ written beside the LAS where a LAZ backend is installed is not published, since every
    published artefact must exist."""
    stage = "diffusion"
    libraries = RESULT_LIBRARIES + ("scipy", "laspy", "lazrs")  # the product, the LAS, whether a LAZ is written
    publishes = labeled_cloud_publishes("dense", las=True)
    diffusion_iterations = checked(luigi.IntParameter, "diffusion_iterations", DiffusionParams.iterations, at_least(0),
                                   "20", description="label diffusion steps (0: the fused labels as they are)")
    diffusion_neighbours = checked(luigi.IntParameter, "diffusion_neighbours", DiffusionParams.neighbours, at_least(1),
                                   "12", description="neighbours of each point in the diffusion graph")
    diffusion_anchor = checked(luigi.FloatParameter, "diffusion_anchor", DiffusionParams.anchor, positive, "0.1",
                               description="weight of a point's own views against its neighbours' in diffusion")

    def requires(self):
        return {"mvs": self.clone(MVS), "transfer": self.clone(LabelTransfer)}

    def settings(self) -> DiffusionParams:
        return DiffusionParams(neighbours=self.diffusion_neighbours, iterations=self.diffusion_iterations,
                               anchor=self.diffusion_anchor)

    def build(self, out_dir: Path) -> dict:
        dense = read_ply(DenseResult(self.input_dir("mvs")).ply_path)
        transferred = TransferredLabels(self.input_dir("transfer"))
        params = self.settings()
        graph = diffusion_graph(ply_xyz(dense), ply_normals(dense), ply_rgb(dense), params)
        with self.step("labels diffused") as progress:
            diffused = diffuse_labels(transferred.probabilities("dense"), transferred.column("dense", "votes"), graph,
                                      params, progress)
        earlier = {name: transferred.column("dense", column) for name, column in
                   (("label_fused", "label"), ("ambiguous_fused", "ambiguous"), ("label_votes", "label_votes"),
                    ("ambiguous_votes", "ambiguous_votes"))}
        write_result(out_dir, "dense", ply_xyz(dense), ply_rgb(dense), fused_columns(diffused, **earlier), las=True)
        changed = float(np.mean(diffused.labels != earlier["label_fused"])) if len(diffused) else 0.0
        log.info("%s: %d points, %.2f %% relabelled", self.stage, len(diffused), 100 * changed)
        return {"dense": {**summary(diffused.labels, diffused.ambiguous), "relabelled_pct": 100 * changed}}
