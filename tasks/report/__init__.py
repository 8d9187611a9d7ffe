"""Report: report.html after Evaluate, the page a person opens.

One self-contained file (no network at view time): report.json's tables, Evaluate's pictures
and an interactive 3D viewer of the labelled dense cloud, whose script (three.js and
viewer/src/main.js, bundled by `make setup` into viewer/dist/viewer.js) is inlined. The bundle's
digest is part of the stage's settings, so a rebuilt viewer rewrites the pages.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import luigi
from luigi.util import inherits

from data.io import write_text
from data.ply import ply_rgb, ply_xyz
from tasks.base import Stage, log
from tasks.cache import file_digest
from tasks.compare import ROWS, Comparison, read_comparison
from tasks.evaluate import Evaluate, read_report
from tasks.geometry import LabelGeometry
from tasks.label_transfer import LabelledClouds
from tasks.mesh import LabeledMesh, MeshResult
from tasks.params import at_least, checked
from tasks.report.page import comparison_section, picture_uri, report_page
from tasks.report.viewer_data import mesh_payload, viewer_payload
from tasks.sfm import SfM, SparseModel

REPORT_HTML = "report.html"
VIEWER_BUNDLE = Path(__file__).resolve().parents[2] / "viewer" / "dist" / "viewer.js"


@dataclass(frozen=True)
class ReportSettings:
    viewer_bundle_sha256: str | None  # None: the viewer is not built, the page says so


def viewer_bundle() -> str | None:
    """The viewer's script, or None when set-up has not built it."""
    return VIEWER_BUNDLE.read_text(encoding="utf-8") if VIEWER_BUNDLE.is_file() else None


def check_viewer_bundle() -> None:
    """Say in the log when the viewer is missing, or older than its sources (the pages would show
    the old viewer)."""
    if not VIEWER_BUNDLE.is_file():
        log.warning("report: the 3D viewer is not built (%s is missing): run `make setup`, which needs npm",
                    VIEWER_BUNDLE)
        return
    viewer = VIEWER_BUNDLE.parents[1]
    sources = [*viewer.joinpath("src").rglob("*.js"), viewer / "package-lock.json"]
    if any(path.stat().st_mtime > VIEWER_BUNDLE.stat().st_mtime for path in sources if path.is_file()):
        log.warning("report: %s is older than the viewer's sources: run `make setup` to rebuild it", VIEWER_BUNDLE)


def picture_paths(report: dict, folder: Path) -> dict[str, Path]:
    """The pictures among the report's artefacts (PNG files, relative to folder), by artefact name."""
    return {key: Path(folder) / path for key, path in report["artefacts"].items() if path.endswith(".png")}


def comparison_html(comparison_dir: Path) -> str:
    """The comparison section of a Comparison folder: its table and pictures."""
    index = read_comparison(comparison_dir)
    pictures = {key: picture_uri(Path(comparison_dir) / path) for key, path in index["artefacts"].items()
                if path.endswith(".png")}
    return comparison_section(index, ROWS, pictures)


def write_report_page(evaluate_dir: Path, labelled_dir: Path, mesh_dir: Path, sfm_dir: Path, destination: Path,
                      max_points: int, max_faces: int, published_in: Path, run_id: str,
                      comparison_dir: Path | None = None) -> dict:
    """report.html from an Evaluate folder (figures, pictures), LabelGeometry's labelled dense cloud,
    LabeledMesh's mesh and SfM's cameras, with a Comparison folder's section where given; its artefact links are
    relative to `published_in`, the folder where the page is published beside report.json, and it
    names the run by `run_id` as report.json does. Returns what the page holds."""
    report = {**read_report(evaluate_dir), "config_id": run_id}
    report["artefacts"] = {key: os.path.relpath(Path(evaluate_dir) / path, published_in)
                           for key, path in report["artefacts"].items()}
    pictures = {key: picture_uri(path) for key, path in picture_paths(report, published_in).items()}
    check_viewer_bundle()
    script = viewer_bundle()
    viewer = None
    if script is not None:
        cloud = LabelledClouds(labelled_dir).cloud("dense")
        meta, points = viewer_payload(ply_xyz(cloud), ply_rgb(cloud), cloud["label"], SparseModel(sfm_dir).cameras,
                                      max_points)
        vertices, triangles, face_labels = MeshResult(mesh_dir).mesh()
        meta["mesh"], mesh_block = mesh_payload(ply_xyz(vertices), ply_rgb(vertices), triangles, face_labels,
                                                (meta["box_min"], meta["box_max"]), max_faces)
        viewer = (meta, points, mesh_block)
    page = report_page(report, pictures, viewer, script,
                       comparison_html(comparison_dir) if comparison_dir is not None else None)
    write_text(destination, page)
    return {"bytes": destination.stat().st_size, "viewer_points": viewer[0]["count"] if viewer else 0,
            "viewer_faces": viewer[0]["mesh"]["faces"] if viewer else 0, "pictures": len(pictures)}


@inherits(Evaluate)
class Report(Stage):
    """report.html: the report's tables and pictures, and the labelled cloud in a 3D viewer."""
    stage = "report"
    report_max_points = checked(luigi.IntParameter, "report_max_points", 400_000, at_least(1), "400000",
                                description="most dense points drawn in report.html's viewer (a random subset)")
    report_max_faces = checked(luigi.IntParameter, "report_max_faces", 120_000, at_least(1), "120000",
                               description="about the most mesh faces in report.html's viewer (decimated)")

    def requires(self):
        return {"evaluate": self.clone(Evaluate), "geometry": self.clone(LabelGeometry),
                "mesh": self.clone(LabeledMesh), "sfm": self.clone(SfM)}

    def settings(self) -> ReportSettings:
        """The bundle's digest, cached by its stat as every input file's (ids are computed often)."""
        return ReportSettings(file_digest(VIEWER_BUNDLE, self.digest_cache()) if VIEWER_BUNDLE.is_file() else None)

    def build(self, out_dir: Path) -> dict:
        return write_report_page(self.input_dir("evaluate"), self.input_dir("geometry"), self.input_dir("mesh"),
                                 self.input_dir("sfm"), out_dir / REPORT_HTML, self.report_max_points,
                                 self.report_max_faces, self.run_dir(),
                                 self.config_id(), self.input_dir("comparison") if "comparison" in self.input() else None)


@inherits(Comparison, Report)
class ComparisonReport(Report):
    """report.html with the comparison against the no-semantics baseline (CompareSemantics)."""

    def requires(self):
        return {**super().requires(), "comparison": self.clone(Comparison)}


def report_page_path(report_dir: Path) -> Path:
    """A Report folder's page."""
    return Path(report_dir) / REPORT_HTML
