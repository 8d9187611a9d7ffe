"""Luigi entry points: `luigi --module workflow FullPipeline --local-scheduler` and friends.

Every stage task is importable from here (`tasks.registry` lists them), so `luigi --module
workflow SfM ...` runs one stage. Importing this module also sets up the log: the stages' own
lines, and a user's mistake or a fault of the machine in one line, without a traceback
(`workflow.logs`).
"""
import logging

from tasks.builtin_scene import BuiltinScene
from tasks.compare import Comparison
from tasks.evaluate import Evaluate
from tasks.params import unknown_pipeline_keys
from tasks.report import Report
from tasks.registry import PIPELINE_STAGES
from workflow.entry import CheckInputs
from workflow.logs import install_logging
from workflow.pipeline import BatchPipeline, CompareSemantics, DatasetRun, EvaluateSegmentation, FullPipeline, Prune

install_logging()
globals().update({stage.__name__: stage for stage in PIPELINE_STAGES})
for _key in unknown_pipeline_keys([BatchPipeline, CompareSemantics, EvaluateSegmentation, FullPipeline, BuiltinScene]):
    logging.getLogger("semantic_photogrammetry").warning(
        "luigi.cfg [pipeline] %s is not a parameter of any task: it has no effect (a typo?)", _key)

__all__ = ["BatchPipeline", "BuiltinScene", "CheckInputs", "CompareSemantics", "Comparison", "DatasetRun",
           "Evaluate", "EvaluateSegmentation", "FullPipeline", "Prune", "Report"]
__all__ += [stage.__name__ for stage in PIPELINE_STAGES]
