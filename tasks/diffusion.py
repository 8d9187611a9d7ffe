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
2. Diffusion (`diffuse_labels`): a point whose views were sure (fused margin, top minus second
   probability, at least `sure_margin`) keeps its probabilities and passes them on; the others
   (no view saw them, their views tied, or were torn) take `iterations` Jacobi steps of
   Q_i <- (anchor * P_i + sum_j w_ij Q_j) / (anchor * |P_i| + sum_j w_ij), starting at Q = P, the
   fused probabilities: their own views weigh `anchor` against their neighbours' (an edge between
   identical points weighs 1). So a point that no view saw takes its surface's label, a torn
   point sides with the sure surface around it, and a sure label is never smoothed away: letting
   every point diffuse cost 1.7 points of accuracy at class borders on training seed 7 with
   ground-truth labels (`DiffusionParams`). Rows sum to 1 (0 where nothing reached a point).
3. Labels: the most probable class; a tie leaves the point unlabelled and `ambiguous`, as in
   LabelTransfer.

One iteration is one sparse product (scipy.sparse, CSR) of the (N, N) graph with the (N, C)
probabilities: ~N * neighbours * C multiply-adds. The graph numbers the points in Morton (Z-curve)
order, so that neighbours lie near each other in memory: measured on a 1.4 M point cloud, the
neighbour search and each product ran 1.7x and 3x faster than in MVS's order
(bench/bench_label_transfer.py prints the stage's seconds per million points). Memory: the graph
(8 bytes an edge), the probabilities as read, in the graph's order, and two iterates; the anchor
is added and the sure rows restored in place (6.2 M points at 96 views: the stage's peak fell
from 2.51 to 2.18 GiB with that and the graph freed before the writing).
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
from tasks.label_transfer import (FusedLabels, LabelTransfer, LabelledClouds, fused_columns, fused_labels,
                                  summary, write_result)
from tasks.mvs import MVS, DenseResult
from tasks.params import at_least, checked

CHUNK_POINTS = 65_536  # points per step of the graph's build and of the anchor's addition: temporaries stay small


@dataclass(frozen=True)
class DiffusionParams:
    """neighbours: the graph's edges per point; iterations: Jacobi steps (0: the fused labels as
    they are); anchor: weight of a point's own views against its neighbours' (module docstring);
    distance_scale: the distance weight's scale, in median spacings; normal_sigma, colour_sigma
    (RGB units, 0..255): the normal and colour weights' scales (each: 0, that weight is not used);
    sure_margin: a point whose fused margin is at least this keeps its fused probabilities (a
    value above 1: every point diffuses).

    Chosen on training seed 7 (960x720, 12 views) with the shipped model, with ground-truth label
    maps, and with those maps corrupted as in tests/test_noisy_labels.py, scored on the points
    fusion labelled against fusion's own labels there (at class borders: ground truth of another
    class within tau):
    - shipped model: 0.9353 -> 0.9365, at borders 0.7108 -> 0.7110; the 1.3 % that fusion left
      unlabelled take labels 0.83 right;
    - ground-truth maps: 0.9795 -> 0.9803, at borders 0.8771 -> 0.8761; the rest 0.92 right;
    - corrupted maps: 0.9253 -> 0.9268, at borders 0.6766 -> 0.6773; the 4 % that fusion left tied
      take labels 0.65 right, and 0.008 % stay ambiguous.
    Every point diffusing (sure_margin 2) gained more elsewhere (0.9375, 0.9814, 0.9316) but lost
    at borders (0.7044, 0.8600, 0.6709); sure_margin 0.1 and 0.3 moved each figure by <= 0.001;
    anchor 1 was no better (0.9362, 0.9800, 0.9260); without colour, with every point diffusing,
    the shipped model's labels were no better (0.9374) and lost more at borders (0.6932).
    """
    neighbours: int = 12
    sure_margin: float = 0.2
    iterations: int = 20
    anchor: float = 0.03
    distance_scale: float = 6.0
    normal_sigma: float = 0.2
    colour_sigma: float = 30.0

    def __post_init__(self):
        if int(self.neighbours) != self.neighbours or self.neighbours < 1:
            raise ValueError(f"neighbours must be a positive integer, got {self.neighbours}")
        if int(self.iterations) != self.iterations or self.iterations < 0:
            raise ValueError(f"iterations must be a non-negative integer, got {self.iterations}")
        for name in ("sure_margin", "anchor", "distance_scale", "normal_sigma", "colour_sigma"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class DiffusionGraph:
    """weights: (N, N) float32 CSR of bilateral edge weights between the points numbered in
    `order` (row r is point order[r]), the order that keeps neighbours near in memory."""
    weights: scipy.sparse.csr_matrix
    order: np.ndarray


def morton_order(xyz: np.ndarray, bits: int = 10) -> np.ndarray:
    """The points' order along a Z-curve through a 2^bits grid over their bounding box."""
    if len(xyz) == 0:
        return np.zeros(0, np.int64)
    low, extent = xyz.min(axis=0), max(float(np.ptp(xyz, axis=0).max()), 1e-12)
    cells = ((xyz - low) * ((2 ** bits - 1) / extent)).astype(np.uint64)
    code = np.zeros(len(xyz), np.uint64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((cells[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return np.argsort(code, kind="stable")


def diffusion_graph(xyz: np.ndarray, normals: np.ndarray | None, rgb: np.ndarray | None,
                    params: DiffusionParams = DiffusionParams(), chunk: int = CHUNK_POINTS) -> DiffusionGraph:
    """The bilateral graph of a cloud (module docstring, step 1): each point's `neighbours`
    nearest other points (fewer in a cloud of fewer points), found and weighed `chunk` points at
    a time (an (chunk, neighbours, 3) gather at most), so that the graph's memory is its own."""
    order = morton_order(np.asarray(xyz, np.float64))
    n = len(order)
    k = min(params.neighbours, n - 1)
    if k < 1:
        return DiffusionGraph(scipy.sparse.csr_matrix((n, n), dtype=np.float32), order)
    xyz = np.asarray(xyz)[order]
    search = neighbour_search(xyz)
    distance, nearest = np.empty((n, k), np.float32), np.empty((n, k), np.int32)
    for start in range(0, n, chunk):  # the search's float64 / int64 answers, a chunk at a time
        found_distance, found = search(xyz[start:start + chunk], k + 1)
        # drop each point itself: first among its neighbours, unless a duplicate of it came first
        itself = found == np.arange(start, start + len(found))[:, None]
        itself[~itself.any(axis=1), -1] = True               # (k + 1 duplicates: drop the farthest)
        others = ~itself
        distance[start:start + chunk] = found_distance[others].reshape(-1, k)
        nearest[start:start + chunk] = found[others].reshape(-1, k)
    positive = distance[:, 0][distance[:, 0] > 0]
    scale = params.distance_scale * float(np.median(positive)) if len(positive) else 0.0
    weight = distance                                        # weighed in place: its memory is the graph's
    if scale > 0:
        np.divide(weight, np.float32(scale), out=weight)
        np.square(weight, out=weight)
        np.negative(weight, out=weight)
        np.exp(weight, out=weight)
    else:
        weight.fill(1.0)
    unit = np.asarray(normals, np.float32)[order] if normals is not None and params.normal_sigma > 0 else None
    colour = np.asarray(rgb, np.float32)[order] if rgb is not None and params.colour_sigma > 0 else None
    for start in range(0, n, chunk):
        rows, ids = slice(start, start + chunk), nearest[start:start + chunk]
        if unit is not None:
            alike = np.minimum(np.abs(np.einsum("ij,ikj->ik", unit[rows], unit[ids])), 1.0)
            weight[rows] *= np.exp((alike - 1.0) / params.normal_sigma)
        if colour is not None:
            difference = np.sum(np.square(colour[rows, None, :] - colour[ids]), axis=2)
            weight[rows] *= np.exp(-difference / (2 * params.colour_sigma ** 2))
    weights = scipy.sparse.csr_matrix((weight.reshape(-1), nearest.reshape(-1), np.arange(0, n * k + 1, k)),
                                      shape=(n, n))
    return DiffusionGraph(weights, order)


def diffuse_labels(probabilities: np.ndarray, views: np.ndarray, graph: DiffusionGraph,
                   params: DiffusionParams = DiffusionParams(), progress=None,
                   chunk: int = CHUNK_POINTS) -> FusedLabels:
    """The fused (N, C) probabilities (rows sum to 1, or 0 where no view saw the point) diffused
    over `graph` (module docstring, step 2), `progress(done, total, message)` after each step;
    `views` (views that saw each point) is carried into the result."""
    own = np.asarray(probabilities, np.float32)[graph.order]
    ranked = np.sort(own, axis=1)
    margin = ranked[:, -1] - ranked[:, -2] if own.shape[1] > 1 else ranked[:, -1]
    del ranked
    sure = ((margin >= params.sure_margin) & (margin > 0))[:, None]
    anchor = np.float32(params.anchor)
    current = own.copy()
    for step in range(params.iterations):
        current = graph.weights @ current
        for start in range(0, len(own), chunk):  # + anchor * own, a chunk at a time: no (N, C) temporary
            current[start:start + chunk] += anchor * own[start:start + chunk]
        np.copyto(current, own, where=sure)
        # Dividing by the row's sum is dividing by anchor * |P_i| + sum_j w_ij |Q_j|: the same
        # where every neighbour holds probabilities, and rows still sum to 1 where a neighbour
        # holds none yet (a point no view saw, before the labels reach it); untouched rows stay 0.
        total = current.sum(axis=1, keepdims=True)
        np.divide(current, total, out=current, where=total > 0)
        if progress:
            progress(step + 1, params.iterations, f"step {step + 1}")
    del own
    diffused = np.empty_like(current)
    diffused[graph.order] = current
    del current
    return fused_labels(diffused.T, views)


# --- the Luigi task -------------------------------------------------------------------------

@inherits(LabelTransfer)
class LabelDiffusion(Stage):
    """The dense labels diffused over the surface (module docstring), as PLY and table (the fused
    and voted labels beside them in the table): LabelGeometry corrects them into the final ones."""
    stage = "diffusion"
    libraries = RESULT_LIBRARIES + ("scipy",)  # the sparse product
    diffusion_iterations = checked(luigi.IntParameter, "diffusion_iterations", DiffusionParams.iterations, at_least(0),
                                   "20", description="label diffusion steps (0: the fused labels as they are)")
    diffusion_neighbours = checked(luigi.IntParameter, "diffusion_neighbours", DiffusionParams.neighbours, at_least(1),
                                   "12", description="neighbours of each point in the diffusion graph")
    diffusion_sure_margin = checked(luigi.FloatParameter, "diffusion_sure_margin", DiffusionParams.sure_margin,
                                    at_least(0), "0.2", description="fused margin at which a point keeps its label "
                                    "in diffusion (above 1: every point diffuses)")
    diffusion_anchor = checked(luigi.FloatParameter, "diffusion_anchor", DiffusionParams.anchor, at_least(0), "0.03",
                               description="weight of a point's own views against its neighbours' in diffusion")

    def requires(self):
        return {"mvs": self.clone(MVS), "transfer": self.clone(LabelTransfer)}

    def settings(self) -> DiffusionParams:
        return DiffusionParams(neighbours=self.diffusion_neighbours, sure_margin=self.diffusion_sure_margin,
                               iterations=self.diffusion_iterations, anchor=self.diffusion_anchor)

    def build(self, out_dir: Path) -> dict:
        dense = read_ply(DenseResult(self.input_dir("mvs")).ply_path)
        transferred = LabelledClouds(self.input_dir("transfer"))
        params = self.settings()
        graph = diffusion_graph(ply_xyz(dense), ply_normals(dense), ply_rgb(dense), params)
        with self.step("labels diffused") as progress:
            diffused = diffuse_labels(transferred.probabilities("dense"), transferred.column("dense", "votes"), graph,
                                      params, progress)
        del graph  # before the writing, which holds the cloud's columns
        earlier = {name: transferred.column("dense", column) for name, column in
                   (("label_fused", "label"), ("ambiguous_fused", "ambiguous"), ("label_votes", "label_votes"),
                    ("ambiguous_votes", "ambiguous_votes"))}
        write_result(out_dir, "dense", ply_xyz(dense), ply_rgb(dense), fused_columns(diffused, **earlier))
        changed = float(np.mean(diffused.labels != earlier["label_fused"])) if len(diffused) else 0.0
        log.info("%s: %d points, %.2f %% with another label than fusion's (most of them had none)", self.stage,
                 len(diffused), 100 * changed)
        return {"dense": {**summary(diffused.labels, diffused.ambiguous), "changed_pct": 100 * changed}}
