"""The pipeline's stages in order: the one list from which the rest follows.

Evaluate requires every stage here (and takes every stage's parameters, so every entry task does),
`report.json` lists each stage's `publishes` as artefacts, and `workflow` exports them. Adding a
stage is one module in tasks/ and one line here.
"""
from tasks.diffusion import LabelDiffusion
from tasks.features import Features
from tasks.geometry import LabelGeometry
from tasks.ingest import Ingest
from tasks.label_transfer import LabelTransfer
from tasks.mask import Mask
from tasks.match import ConstrainedMatch
from tasks.mesh import LabeledMesh
from tasks.mvs import MVS
from tasks.segment import Segment
from tasks.sfm import SfM

PIPELINE_STAGES = (
    Ingest,
    Segment,
    Features,
    ConstrainedMatch,
    Mask,
    SfM,
    MVS,
    LabelTransfer,
    LabelDiffusion,
    LabelGeometry,
    LabeledMesh,
)
