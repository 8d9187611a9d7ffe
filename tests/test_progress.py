"""Progress of the long stages: the tracker's ETA, its throttled scheduler updates, log lines
without a terminal and a live line on one, and a real luigid showing a running stage's progress."""
from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import re
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from tasks.progress import SCHEDULER_EVERY_S, Progress, duration

REPO_ROOT = Path(__file__).resolve().parents[1]
LUIGI = Path(sys.executable).with_name("luigi")
ETA = re.compile(r"^\d+/\d+ .+, ETA \d+(\.\d)? (s|min)")


class FakeClock:
    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def progress_log(caplog):
    """The records of the project's logger, once each (it does not propagate to the root, where
    caplog listens, once `workflow` has set up the log)."""
    logger = logging.getLogger("semantic_photogrammetry")
    level, propagate = logger.level, logger.propagate
    logger.addHandler(caplog.handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    yield caplog
    logger.removeHandler(caplog.handler)
    logger.setLevel(level)
    logger.propagate = propagate


def messages(caplog) -> list[str]:
    return [record.getMessage() for record in caplog.records if record.name == "semantic_photogrammetry"]


def test_duration_reads_as_a_person_says_it():
    assert [duration(s) for s in (0.04, 4.24, 45, 65, 3599, 7380)] == [
        "0.0 s", "4.2 s", "45 s", "1 min 05 s", "59 min 59 s", "2 h 03 min"]


def test_eta_is_what_remains_at_the_rate_so_far():
    clock = FakeClock()
    progress = Progress("mvs", "depth maps", total=10, clock=clock)
    assert progress.eta(clock()) is None and progress.status(clock()) == "0/10 depth maps"
    clock.now = 10.0
    progress(2, 10, "depth map 0001")  # 0.2 per second, 8 to go
    assert progress.rate(clock()) == pytest.approx(0.2)
    assert progress.eta(clock()) == pytest.approx(40.0)
    assert progress.status(clock()) == "2/10 depth maps, ETA 40 s (depth map 0001)"
    clock.now = 30.0
    progress.advance(3)  # 5 in 30 s: 5 more take 30 s
    assert progress.count == 5 and progress.eta(clock()) == pytest.approx(30.0)
    assert progress.status(clock()) == "5/10 depth maps, ETA 30 s"


def test_scheduler_updates_at_most_every_second_and_always_the_last(progress_log):
    clock = FakeClock()
    sent = []
    progress = Progress("match", "pairs matched", scheduler=lambda *update: sent.append((clock(), *update)),
                        clock=clock)
    for done in range(1, 51):  # one pair every 0.15 s
        clock.now = 0.15 * done
        progress(done, 50, f"pair {done}")
    times = [t for t, _, _ in sent]
    assert times[0] == pytest.approx(0.15)  # the first at once
    assert all(b - a >= SCHEDULER_EVERY_S for a, b in zip(times, times[1:-1]))
    assert len(sent) <= 7.5 / SCHEDULER_EVERY_S + 2
    _, percentage, message = sent[1]
    assert 0 < percentage < 100 and ETA.match(message), message
    assert sent[-1][1:] == (100.0, "50/50 pairs matched in 7.5 s (pair 50)")
    progress.done()
    progress(51, 50)  # a finished step says nothing more
    assert len(sent) == len(times)


def test_without_a_terminal_a_log_line_for_the_first_item_then_every_ten_seconds(progress_log):
    clock = FakeClock()
    progress = Progress("segment", "images segmented", clock=clock, log_every=10.0)
    for done in range(1, 101):  # one image a second
        clock.now = float(done)
        progress(done, 100, f"{done:04d}")
    lines = messages(progress_log)
    assert lines[0] == "segment: 1/100 images segmented, ETA 1 min 39 s (0001)"
    assert [int(line.split()[1].split("/")[0]) for line in lines[:-1]] == list(range(1, 100, 10))
    assert lines[-1] == "segment: 100/100 images segmented in 1 min 40 s (0100)"


def test_a_step_that_ends_short_says_how_far_it_got(progress_log):
    clock = FakeClock()
    sent = []
    with Progress("sfm", "images registered", scheduler=lambda *update: sent.append(update), clock=clock) as progress:
        clock.now = 2.0
        progress(2, 8)
        clock.now = 2.5
        progress(7, 8, "412 points")  # within a second of the last update: not sent
    assert messages(progress_log)[-1] == "sfm: 7/8 images registered in 2.5 s (412 points)"
    assert sent[-1] == (87.5, "7/8 images registered in 2.5 s (412 points)")


def test_on_a_terminal_one_live_line_rewritten_then_a_log_line(progress_log):
    clock, terminal = FakeClock(), io.StringIO()
    progress = Progress("ingest", "images ingested", live=terminal, clock=clock)
    for done in range(1, 4):
        clock.now = float(done)
        progress(done, 4, f"image_{done}")
    drawn = terminal.getvalue()
    assert "\n" not in drawn
    assert drawn.split("\r")[1:] == ["ingest: 1/4 images ingested, ETA 3.0 s (image_1)",
                                     "ingest: 2/4 images ingested, ETA 2.0 s (image_2)",
                                     "ingest: 3/4 images ingested, ETA 1.0 s (image_3)"]
    assert messages(progress_log) == []  # the live line instead
    clock.now = 4.0
    progress(4, 4)
    width = len("ingest: 3/4 images ingested, ETA 1.0 s (image_3)")
    assert terminal.getvalue().endswith("\r" + " " * width + "\r")  # the line is cleared
    assert messages(progress_log) == ["ingest: 4/4 images ingested in 4.0 s"]


def test_a_stage_step_runs_outside_a_worker(small_scene, tmp_path, progress_log):
    from tasks.ingest import Ingest
    progress = Ingest(dataset=str(small_scene), output_root=str(tmp_path)).step("images ingested")
    progress(1, 1)  # no scheduler to tell: the log only
    assert messages(progress_log)[-1].startswith("ingest: 1/1 images ingested in ")


# ------------------------------------------------------------------------------ a real luigid

def running_tasks(port: int) -> list[dict]:
    query = json.dumps({"status": "RUNNING", "upstream_status": "", "search": ""})
    url = f"http://127.0.0.1:{port}/api/task_list?data={urllib.parse.quote(query)}"
    with urllib.request.urlopen(url, timeout=5) as answer:
        return list(json.load(answer)["response"].values())


@contextlib.contextmanager
def process(args: list[str], log: Path | None = None):
    """A subprocess in its own session, stopped with everything it started when the block ends."""
    out = log.open("w") if log else subprocess.DEVNULL
    child = subprocess.Popen(args, cwd=REPO_ROOT, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield child
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGTERM)
        child.wait(30)
        if log:
            out.close()


def test_luigid_shows_a_running_stage_progress_and_eta(small_scene, tmp_path, luigid):
    """Segment (the shipped model, one image at a time, in one block of images) under a real luigid
    on the loopback: its percentage and a status message with an ETA reach the scheduler while it runs."""
    port = luigid
    log = tmp_path / "worker.txt"
    args = [str(LUIGI), "--module", "workflow", "Segment", "--dataset", str(small_scene),
            "--output-root", str(tmp_path / "out"), "--max-image-size", "320",
            "--scheduler-host", "127.0.0.1", "--scheduler-port", str(port)]
    seen = []
    with process(args, log) as worker:
        deadline = time.monotonic() + 60
        while worker.poll() is None and time.monotonic() < deadline:
            seen += [(t["name"], t["progress_percentage"], t["status_message"]) for t in running_tasks(port)
                     if t["progress_percentage"] is not None]
            if any(0 < percentage < 100 and ETA.match(message or "") for _, percentage, message in seen):
                break
            time.sleep(0.05)
        worker.wait(60)
    assert worker.returncode == 0, log.read_text()
    shown = [(name, percentage, message) for name, percentage, message in seen
             if 0 < percentage < 100 and ETA.match(message or "")]
    assert shown, f"luigid never showed a running stage's progress with an ETA; it showed {seen}"
    assert shown[0][0] in ("Ingest", "SegmentBlock"), shown


def test_features_report_each_image_as_it_finishes(tmp_path):
    """ORB in threads reports as each image finishes; COLMAP's SIFT after each chunk of images (and
    chunked extraction gives the features of one call)."""
    import cv2
    import numpy as np

    from tasks.features import extract_folder
    rng = np.random.default_rng(0)
    files = [f"{i}.png" for i in range(3)]
    for name in files:
        cv2.imwrite(str(tmp_path / name), (cv2.GaussianBlur(rng.random((120, 160)), (5, 5), 2) * 255).astype(np.uint8))
    for method in ("orb", "sift"):
        reported = []
        features = extract_folder(tmp_path, files, method, 200, progress=lambda *call: reported.append(call[:2]))
        assert list(features) == ["0", "1", "2"]
        assert reported[-1] == (3, 3) and reported == sorted(reported), (method, reported)
        if method == "orb":
            assert reported == [(1, 3), (2, 3), (3, 3)]


def test_sift_in_chunks_reports_each_chunk_and_finds_the_features_of_one_call(tmp_path, monkeypatch):
    import cv2
    import numpy as np

    import tasks.features as features
    rng = np.random.default_rng(1)
    files = [f"{i}.png" for i in range(9)]
    for name in files:
        cv2.imwrite(str(tmp_path / name), (cv2.GaussianBlur(rng.random((120, 160)), (5, 5), 2) * 255).astype(np.uint8))
    monkeypatch.setattr(features, "SIFT_CHUNK_IMAGES", 4)
    reported = []
    chunked = features.extract_folder(tmp_path, files, "sift", 300, progress=lambda *call: reported.append(call[:2]))
    assert reported == [(4, 9), (8, 9), (9, 9)]
    monkeypatch.setattr(features, "SIFT_CHUNK_IMAGES", 100)
    whole = features.extract_folder(tmp_path, files, "sift", 300)
    for name in whole:
        np.testing.assert_array_equal(chunked[name][0], whole[name][0])
        np.testing.assert_array_equal(chunked[name][1], whole[name][1])
