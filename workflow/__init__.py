"""Luigi entry points: `luigi --module workflow FullPipeline --local-scheduler` and friends.

Every stage task is importable from here, so `luigi --module workflow SfM ...` runs one stage.
"""
from tasks.builtin_scene import BuiltinScene
from tasks.compare import CompareSemantics, Comparison
from tasks.evaluate import Evaluate
from tasks.evaluate_segmentation import EvaluateSegmentation
from tasks.features import Features
from tasks.ingest import Ingest
from tasks.label_transfer import LabelTransfer
from tasks.mask import Mask
from tasks.match import ConstrainedMatch
from tasks.mvs import MVS
from tasks.segment import Segment
from tasks.sfm import SfM
from workflow.pipeline import BatchPipeline, DatasetRun, FullPipeline

__all__ = ["BatchPipeline", "BuiltinScene", "CompareSemantics", "Comparison", "ConstrainedMatch", "DatasetRun",
           "Evaluate", "EvaluateSegmentation", "Features", "FullPipeline", "Ingest", "LabelTransfer", "MVS",
           "Mask", "Segment", "SfM"]
