"""The built-in synthetic scene as a Luigi task: the default dataset, generated on first use.

The scene lives at OUTPUT/builtin/<name>, its name saying what it is (layout where not the facade,
seed, views, size), so each configuration has its own results folder OUTPUT/<name>/. The folder is complete when its marker
carries the current generator id (configuration and generator code); a changed generator
renders the scene again in place, and the stages see new contents.
"""
from __future__ import annotations

from pathlib import Path

import luigi

from data.io import read_json, write_json
from tasks.cache import build_folder, code_version, config_digest
from scenes.layout import LAYOUTS, SceneConfig
from tasks.params import at_least, checked, shared_parameter

MARKER = ".builtin_scene.json"


class BuiltinScene(luigi.Task):
    """Render the synthetic scene into OUTPUT/builtin/<name> (a dataset folder)."""

    output_root = shared_parameter(luigi.Parameter, "output")
    seed = checked(luigi.IntParameter, "BuiltinScene-seed", SceneConfig.seed, at_least(0), "1")
    views = checked(luigi.IntParameter, "BuiltinScene-views", SceneConfig.n_views, at_least(2), "12")
    width = checked(luigi.IntParameter, "BuiltinScene-width", SceneConfig.width, at_least(64), "960")
    height = checked(luigi.IntParameter, "BuiltinScene-height", SceneConfig.height, at_least(64), "720")
    layout = checked(luigi.ChoiceParameter, "BuiltinScene-layout", SceneConfig.layout, choices=LAYOUTS,
                     example="street", description="facade: one building seen from an arc; street: "
                     "buildings side by side seen from across the street, photos in no order")

    geo = checked(luigi.BoolParameter, "BuiltinScene-geo", SceneConfig.geo, example="true",
                  parsing=luigi.BoolParameter.EXPLICIT_PARSING,
                  description="photos as JPEG with phone-like GPS in their EXIF, and on the facade a "
                              "gcp_list.txt of six surveyed points (three of them check points)")

    def scene_config(self) -> SceneConfig:
        return SceneConfig(seed=self.seed, n_views=self.views, width=self.width, height=self.height,
                           layout=self.layout, geo=self.geo)

    def scene_name(self) -> str:
        layout = "" if self.layout == "facade" else f"{self.layout}-"
        geo = "-geo" if self.geo else ""
        return f"synthetic-{layout}seed{self.seed}-{self.views}views-{self.width}x{self.height}{geo}"

    def dataset_root(self) -> Path:
        return (Path(self.output_root) / "builtin" / self.scene_name()).resolve()

    def generator_id(self) -> str:
        return config_digest({"config": repr(self.scene_config()), "code": code_version("scenes.synthetic")})

    def is_current(self, folder: Path) -> bool:
        marker = Path(folder) / MARKER
        try:
            return read_json(marker).get("generator_id") == self.generator_id()
        except (OSError, ValueError, AttributeError):  # missing or damaged: render the scene again
            return False

    def output(self):
        return luigi.LocalTarget(str(self.dataset_root()))

    def complete(self) -> bool:
        return self.is_current(self.dataset_root())

    def run(self):
        from scenes.synthetic import generate_scene
        with build_folder(self.dataset_root(), self.is_current, "builtin scene") as tmp:
            if tmp is not None:
                generate_scene(tmp, self.scene_config())
                write_json(tmp / MARKER, {"generator_id": self.generator_id()})
