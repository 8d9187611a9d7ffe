"""Luigi entry points: `luigi --module workflow FullPipeline --local-scheduler` and friends.

Every stage task is importable from here, so `luigi --module workflow SfM ...` runs one stage.
Importing this module also sets up the log: the stages' own lines, and a user's mistake or a
fault of the machine in one line, without a traceback (`workflow.logs`).
"""
from tasks.builtin_scene import BuiltinScene
from tasks.compare import Comparison
from tasks.evaluate import Evaluate
from tasks.features import Features
from tasks.ingest import Ingest
from tasks.label_transfer import LabelTransfer
from tasks.mask import Mask
from tasks.match import ConstrainedMatch
from tasks.mvs import MVS
from tasks.segment import Segment
from tasks.sfm import SfM
from workflow.entry import CheckInputs
from workflow.logs import install_logging
from workflow.pipeline import BatchPipeline, CompareSemantics, DatasetRun, EvaluateSegmentation, FullPipeline

install_logging()

__all__ = ["BatchPipeline", "BuiltinScene", "CheckInputs", "CompareSemantics", "Comparison", "ConstrainedMatch",
           "DatasetRun", "Evaluate", "EvaluateSegmentation", "Features", "FullPipeline", "Ingest", "LabelTransfer",
           "MVS", "Mask", "Segment", "SfM"]
