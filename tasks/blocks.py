"""Per-image stages run as blocks of images, so that several workers share one dataset.

A stage whose work is per image (Segment, Features, MVS's depth maps) is a `BlockedStage`: its
`run` first yields one `ImageBlock` task per `BLOCK_IMAGES` images of its list (Ingest's; MVS's:
the registered views) (a Luigi dynamic dependency,
which the worker processes of the run's `--workers N`, and under `luigid` any `--assistant`
worker, can take), then builds its own folder from theirs. Each block is a stage folder of its
own (`<stage>_block-<id>`, whole or absent like any other), its id the stage's configuration and
the block's place in the list; the stage's folder links the blocks' files (a hard link, a copy
where the file system has none) and combines their tables, so it holds exactly what one worker
writing every image would, and readers never see the blocks.
"""
from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import luigi

from tasks.base import STAGE_RECORD, Stage, is_stage_folder, record_digest, stage_record
from tasks.ingest import IngestedImages

BLOCK_IMAGES = 8  # images per block task: small enough to share a survey, large enough to amortise a task
# where a hard link cannot be made but a copy can: another file system, or one without links
_NO_LINK = {errno.EXDEV, errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK}


class ImageBlock(Stage):
    """Images [block_first, block_first + block_count) of the stage's `block_names`, through its
    `build_block`; a subclass inherits the stage's parameters and names it (`stage_class`), and
    its `stage` is `<the stage's>_block`. Its id is the stage's whole configuration (parameters,
    settings, upstream ids, dataset files, code) and the block's place in the list."""
    stage_class: type = None
    block_first = luigi.IntParameter(description="index of the block's first image in the stage's list")
    block_count = luigi.IntParameter(description="images in the block")

    def requires(self):
        return self.clone(self.stage_class).requires()

    def config_params(self) -> dict:
        return {"block": [self.block_first, self.block_count], "of": self.clone(self.stage_class).config_params()}

    def build(self, out_dir: Path) -> dict:
        stage = self.clone(self.stage_class)  # Luigi's cached instance: restore it after
        names = stage.block_names()[self.block_first:self.block_first + self.block_count]
        stage.tell_scheduler = self.tell_scheduler  # the work's progress is this task's, in luigid's UI
        try:
            return stage.build_block(names, out_dir)
        finally:
            del stage.tell_scheduler


def link_block_files(block_dir: Path, out_dir: Path, tables: tuple[str, ...]) -> None:
    """Every file of a whole block folder into out_dir (a hard link, or a copy where none can be
    made), except its record and its `tables`; two blocks that write the same file are a bug."""
    if not is_stage_folder(block_dir):
        raise RuntimeError(f"block folder {block_dir} is not whole")
    for root, _, files in os.walk(block_dir):
        relative = Path(root).relative_to(block_dir)
        for name in files:
            if relative == Path(".") and name in (STAGE_RECORD, *tables):
                continue
            source, target = Path(root) / name, out_dir / relative / name
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(source, target)
            except OSError as err:
                if err.errno not in _NO_LINK:
                    raise
                shutil.copy2(source, target)


class BlockedStage(Stage):
    """A per-image stage run as `ImageBlock`s: `block_class` names its block task, `build_block
    (names, out_dir)` does the work for some images and returns the block's summary,
    `combine_blocks(out_dir, block_dirs)` writes what spans all images (its tables) and returns
    the stage's summary."""
    block_class: type = None
    block_tables: tuple[str, ...] = ()  # tables of a block that `combine_blocks` combines (not linked)

    def block_names(self) -> list[str]:
        """The images that the blocks share out, in order: Ingest's list."""
        return IngestedImages(self.input_dir("ingest")).names

    def block_size(self) -> int:
        return BLOCK_IMAGES

    def blocks(self) -> list[ImageBlock]:
        n, size = len(self.block_names()), max(1, self.block_size())
        return [self.clone(self.block_class, block_first=first, block_count=min(size, n - first))
                for first in range(0, n, size)]

    def run(self):
        yield self.blocks()  # Luigi runs them (on any worker) and then this method again from the top
        super().run()

    def build(self, out_dir: Path) -> dict:
        block_dirs = self.block_dirs()
        for block_dir in block_dirs:
            link_block_files(block_dir, out_dir, self.block_tables)
        return self.combine_blocks(out_dir, block_dirs)

    def block_dirs(self) -> list[Path]:
        return [Path(block.output().path) for block in self.blocks()]

    def upstream_records(self) -> dict[str, str | None]:
        """Its inputs' builds and its blocks' (the folders it links its files from)."""
        return {**super().upstream_records(), **{path.name: record_digest(path) for path in self.block_dirs()}}

    def work_seconds(self) -> float:
        """The blocks' seconds: the stage's work, which its own run only links and combines (with
        N workers, more than the wall time)."""
        return sum(stage_record(block_dir)["seconds"] for block_dir in self.block_dirs())

    def build_block(self, names: list[str], out_dir: Path) -> dict:
        raise NotImplementedError

    def combine_blocks(self, out_dir: Path, block_dirs: list[Path]) -> dict:
        raise NotImplementedError
