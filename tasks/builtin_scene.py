"""The built-in synthetic scene as a Luigi task: the default dataset, generated on first use."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import luigi

from tasks.base import shared_parameter


class BuiltinScene(luigi.Task):
    """Render the synthetic scene into OUTPUT/builtin/<config id>/synthetic (a dataset folder)."""

    output_root = shared_parameter(luigi.Parameter, "output", "output")
    seed = luigi.IntParameter(default=0)
    views = luigi.IntParameter(default=12)
    width = luigi.IntParameter(default=960)
    height = luigi.IntParameter(default=720)

    def scene_config(self):
        from data.synthetic import SceneConfig
        return SceneConfig(seed=self.seed, n_views=self.views, width=self.width, height=self.height)

    def dataset_root(self) -> Path:
        key = json.dumps({"seed": self.seed, "views": self.views, "size": [self.width, self.height]})
        config_id = hashlib.sha1(key.encode()).hexdigest()[:10]
        return (Path(self.output_root) / "builtin" / config_id / "synthetic").resolve()

    def output(self):
        return luigi.LocalTarget(str(self.dataset_root()))

    def run(self):
        from data.synthetic import generate_scene
        with self.output().temporary_path() as tmp:
            generate_scene(Path(tmp), self.scene_config())
