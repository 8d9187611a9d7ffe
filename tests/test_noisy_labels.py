"""Label maps 30 % wrong in random blobs, with windows grown in every view (by 2 px at the test's
320 px, 6 px at 960): with MVS's label checks off (`--mvs-label-check false`, for labels known to
be noisy) the geometry must not pay for them, and the 3D labels must outvote the random part."""
from __future__ import annotations

import luigi
import numpy as np
import pytest

from data.io import read_json, read_label_map
from scenes.corruption import corrupt_dataset, corrupt_labels

pytestmark = pytest.mark.slow  # end-to-end runs and real data: `make quick` leaves them out


def test_corruption_paints_a_third_of_the_map_wrong_and_grows_windows():
    labels = np.full((120, 160), 1, np.uint8)
    labels[40:60, 50:70] = 2                                    # one window
    labels[:20] = 4                                             # sky
    blobs = corrupt_labels(labels, np.random.default_rng(0), window_growth_px=0)
    assert 0.3 <= np.mean(blobs != labels) < 0.4
    grown = corrupt_labels(labels, np.random.default_rng(0), blob_share=0.0)
    expected = labels.copy()
    expected[34:66, 44:76] = 2                                  # 6 px on every side (a square kernel)
    assert np.array_equal(grown, expected)


def test_per_view_corruption_grows_or_shrinks_each_views_windows_by_its_own_draw(tmp_path):
    from data.io import write_label_map
    labels = np.full((120, 160), 1, np.uint8)
    labels[40:60, 50:70] = 2
    (tmp_path / "clean" / "labels").mkdir(parents=True)
    for k in range(12):
        write_label_map(tmp_path / "clean" / "labels" / f"view_{k:03d}.png", labels)
    growths = []
    for kind in ("systematic", "per-view"):
        out = corrupt_dataset(tmp_path / "clean", tmp_path / kind, kind=kind, blob_share=0.0)
        for path in sorted((out / "labels").glob("*.png")):
            window = np.argwhere(read_label_map(path) == 2)
            growths.append((kind, int(window[:, 0].max()) - 59))              # rows below the window's last
            assert np.array_equal(read_label_map(path), corrupt_labels(labels, None, 0.0, growths[-1][1]))
    assert {g for kind, g in growths if kind == "systematic"} == {6}
    per_view = [g for kind, g in growths if kind == "per-view"]
    assert all(-6 <= g <= 6 for g in per_view) and len(set(per_view)) >= 4 and min(per_view) < 0


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The built-in scene at 12 views (each surface point seen by several, as in a survey), clean
    and corrupted, both through the pipeline with their label maps as the segmenter."""
    from scenes.synthetic import SceneConfig, generate_scene
    from workflow import FullPipeline
    root = tmp_path_factory.mktemp("noisy")
    clean = root / "clean"
    generate_scene(clean, SceneConfig(n_views=12, width=320, height=240))
    corrupted = corrupt_dataset(clean, root / "corrupted", seed=1, window_growth_px=2)  # 6 px at 960 px
    share = np.mean([np.mean(read_label_map(p) != read_label_map(clean / "labels" / p.name))
                     for p in sorted((corrupted / "labels").glob("*.png"))])
    reports = {}
    for name, dataset in (("clean", clean), ("corrupted", corrupted)):
        # label maps known to be noisy: MVS's label checks off, as the README says
        task = FullPipeline(dataset=str(dataset), output=str(root / "out"), segmenter="gt", max_image_size=320,
                            mvs_label_check=False)
        assert luigi.build([task], local_scheduler=True, workers=1, log_level="WARNING")
        reports[name] = read_json(root / "out" / dataset.name / "report.json")
    return reports, share


def test_noisy_labels_cost_no_surface(runs):
    reports, share = runs
    assert share > 0.3
    clean, noisy = reports["clean"]["mvs"], reports["corrupted"]["mvs"]
    # measured 0.948 x (0.654, 0.690); the same code gave 0.966 x on 2026-12-17 and 0.947 x a day
    # later with the dependencies then current (OpenCV 5.0 or 5.1, pycolmap 4.2.0 or 4.2.1 alike)
    assert noisy["completeness"] >= 0.93 * clean["completeness"]
    # sky under a wrong blob is not masked: a little noise against the sky
    assert noisy["accuracy"] > 0.97                                       # measured 0.976 (clean 0.983)


def test_noisy_labels_are_outvoted_in_3d(runs):
    reports, share = runs
    dense, fused = (reports["corrupted"]["label_transfer"][key] for key in ("dense", "dense_fused"))
    # the blobs differ from view to view and are outvoted; the grown windows are in every view
    assert fused["accuracy"] > 0.88 and fused["accuracy"] > 1 - share + 0.15  # measured 0.903 (clean 0.963)
    # as many views for two classes: fusion leaves a tie (4 % of the points), diffusion gives it
    # its surface's label, less often right than the points whose views agreed (all: 0.888)
    assert fused["ambiguous_pct"] > 2 and dense["ambiguous_pct"] < 0.5      # measured 4.03, 0.005
    assert dense["labeled_pct"] > fused["labeled_pct"] + 2
    diffused = reports["corrupted"]["label_transfer"]["dense_before_geometry"]
    assert diffused["accuracy"] > 0.86                                      # measured 0.880
    # at 320 px the windows are set back by too few point spacings for geometry to tell them from
    # the wall (it needs twice its wall band): it only takes the obstacles off the facade
    assert dense["accuracy"] >= diffused["accuracy"] - 0.002                # measured 0.884
    assert reports["corrupted"]["mesh"]["face_accuracy"] > 0.86              # measured 0.881 (clean 0.960)


def test_the_grown_windows_are_an_error_that_every_view_repeats(runs):
    """What the maps allow: the grown windows cover building in every view that sees it, so no
    view is right there and the share a labelling taken from the views' labels can get right falls
    (measured: fusion's accuracy, on its own points, stays under it)."""
    reports, _ = runs
    clean, noisy = (reports[name]["label_transfer"]["dense_views"] for name in ("clean", "corrupted"))
    building = [views["per_class"]["building"]["no_view_right_pct"] for views in (clean, noisy)]
    assert building[1] > building[0] + 4                                   # measured 8.6 against 1.2 %
    assert noisy["accuracy_ceiling"] < clean["accuracy_ceiling"] - 0.04     # measured 0.923 against 0.982
    assert noisy["most_views_wrong_pct"] > 15 and clean["most_views_wrong_pct"] < 6  # measured 19.7, 3.7
    fused = reports["corrupted"]["label_transfer"]["dense_fused"]
    assert fused["accuracy"] < noisy["accuracy_ceiling"]                  # measured 0.890
