"""Depth backends, chosen by name (`--mvs-backend`): one small loader, in the manner of
hloc's extractors and matchers. A backend is a module here that defines

    NAME                the name it is chosen by
    Settings            a frozen dataclass of its settings (hashed in full into MVS's id)
    PARAMETERS          {MVS Luigi parameter: Settings field} for the settings users set
    check()             raises InputError when it cannot run on this machine (before any work)
    depth_maps(cameras, images, masks, labels, sparse, neighbours, settings, progress)
                        -> one `tasks.mvs.depth.DepthResult` per camera
    PER_VIEW            (optional, default False) True where `depth_maps` also takes `views=`
                        (cameras to compute, reading only theirs and their neighbours' arrays):
                        MVS then runs blocks of views as tasks that workers share

and one line in BACKENDS. Fusion and scoring are the same for every backend.
"""
from __future__ import annotations

import importlib
from types import ModuleType

# name -> module
BACKENDS = {
    "sgbm": "tasks.mvs.backends.sgbm",
    "patchmatch-cuda": "tasks.mvs.backends.patchmatch_cuda",
}
DEFAULT_BACKEND = "sgbm"


def backend(name: str) -> ModuleType:
    """The backend module of a name; ValueError for an unknown one."""
    if name not in BACKENDS:
        raise ValueError(f"unknown MVS backend {name!r}: choose one of {', '.join(BACKENDS)}")
    return importlib.import_module(BACKENDS[name])
