"""The house in order: a stage added through the registry alone reaches the report; imports flow
one way (data < scoring < tasks < workflow; training and bench on top) without a circle; no module
grows past 700 lines."""
from __future__ import annotations

import ast
from pathlib import Path

import luigi
import pytest
from luigi.util import inherits

from data.io import read_json
from tasks.base import Stage
from tasks.ingest import Ingest, IngestedImages

REPO_ROOT = Path(__file__).resolve().parents[1]
LAYERS = {"data": 0, "scenes": 1, "scoring": 1, "converters": 1, "tasks": 2, "workflow": 3, "training": 3,
          "bench": 4}


@inherits(Ingest)
class ToyStage(Stage):
    """A stage that only the registry knows of: it counts the ingested images."""
    stage = "toy"
    publishes = {"toy_count": "count.txt"}

    def requires(self):
        return {"ingest": self.clone(Ingest)}

    def build(self, out_dir: Path) -> dict:
        count = len(IngestedImages(self.input_dir("ingest")).names)
        (out_dir / "count.txt").write_text(f"{count}\n")
        return {"images": count}


def test_a_stage_added_to_the_registry_reaches_the_report(small_scene, tmp_path, monkeypatch):
    from tasks import registry
    from workflow import FullPipeline
    monkeypatch.setattr(registry, "PIPELINE_STAGES", (*registry.PIPELINE_STAGES, ToyStage))
    task = FullPipeline(dataset=str(small_scene), output=str(tmp_path), segmenter="gt", max_image_size=320)
    assert luigi.build([task], local_scheduler=True, log_level="WARNING")
    run_dir = task.stage_task().run_dir()
    report = read_json(run_dir / "report.json")
    assert (run_dir / report["artefacts"]["toy_count"]).read_text() == "6\n"
    assert "toy" in report["timings_s"]


def project_modules() -> dict[str, Path]:
    modules = {}
    for package in LAYERS:
        for path in (REPO_ROOT / package).rglob("*.py"):
            parts = path.relative_to(REPO_ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def imports_of(path: Path, modules: dict[str, Path]) -> set[str]:
    """Project modules a file imports, anywhere in it (lazy imports count as much)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        found.update(name for name in names if name in modules)
    return found


def test_no_two_stages_publish_one_key():
    """Evaluate's artefacts are one dict over the registry's stages: a key published twice would
    silently point at the later stage's file."""
    from tasks import registry
    keys = [key for cls in registry.PIPELINE_STAGES for key in cls.publishes]
    assert len(keys) == len(set(keys)), sorted(key for key in keys if keys.count(key) > 1)


def test_imports_flow_one_way_without_a_circle():
    modules = project_modules()
    graph = {name: imports_of(path, modules) - {name} for name, path in modules.items()}
    upward = [(a, b) for a, deps in graph.items() for b in deps
              if LAYERS[b.split(".")[0]] > LAYERS[a.split(".")[0]]]
    assert not upward, f"imports from a lower layer up: {upward}"
    same_layer = [(a, b) for a, deps in graph.items() for b in deps
                  if a.split(".")[0] != b.split(".")[0] and LAYERS[a.split(".")[0]] == LAYERS[b.split(".")[0]]]
    assert not same_layer, f"imports across packages of one layer: {same_layer}"
    # no circle: a depth-first search finds no edge back to a module on the current path
    state: dict[str, int] = {}

    def visit(name: str, path: list[str]) -> None:
        state[name] = 1
        for dep in sorted(graph[name]):
            if dep.startswith(name + ".") or name.startswith(dep + "."):
                continue  # a package and its own modules
            assert state.get(dep) != 1, f"import circle: {' -> '.join(path + [dep])}"
            if dep not in state:
                visit(dep, path + [dep])
        state[name] = 2

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_no_module_over_700_lines():
    long = {str(path.relative_to(REPO_ROOT)): n for path in project_modules().values()
            if (n := len(path.read_text().splitlines())) > 700}
    assert not long, long


def test_an_installed_copy_holds_every_package():
    """pyproject's packages are found with their subpackages: a list of the top-level names left
    tasks/mvs, tasks/report and tasks/segment out of a wheel."""
    import tomllib
    setuptools = pytest.importorskip("setuptools")
    find = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    installed = set(setuptools.find_packages(str(REPO_ROOT), include=find["include"]))
    packages = {".".join(path.parent.relative_to(REPO_ROOT).parts)
                for top in LAYERS for path in (REPO_ROOT / top).rglob("__init__.py")}
    assert "tasks.segment" in packages and packages <= installed, sorted(packages - installed)


def test_every_stage_runs_on_its_own_with_luigi_cfg_defaults(tmp_path):
    """`luigi --module workflow SfM --dataset X` builds a stage from the dataset alone: every
    parameter, `output_root` included, has a default from luigi.cfg or the code."""
    from tasks import registry
    from workflow import Evaluate
    for cls in (*registry.PIPELINE_STAGES, Evaluate):
        task = cls(dataset=str(tmp_path))
        assert task.output_root == "output", cls.__name__
        assert task.requires() is not None
