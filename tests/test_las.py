"""The labelled dense cloud as LAS 1.4: read back by laspy itself, with the contract's class codes,
the Classification Lookup VLR, votes and the other per-point columns as extra bytes; LAZ where a
LAZ backend is installed; LabelDiffusion's LAS holds exactly its PLY's points."""
from __future__ import annotations

import struct

import laspy
import numpy as np
import pytest

from data.classes import CLASS_NAMES, NUM_CLASSES
from data.las import LAZ_AVAILABLE, read_las, write_las
from data.ply import ply_xyz

# The contract's table (CONTRACT.md, "Additions (wave 2)"), written out here to pin it.
CONTRACT_CODE = {0: 1, 1: 6, 2: 64, 3: 65, 4: 66, 5: 5, 6: 2, 7: 67}
DESCRIPTIONS = {"votes": "views that voted", "agreement": "winner's share", "ambiguous": "tie"}


def labelled_cloud(n=500, centre=(1000.0, -50.0, 3.0), size=20.0, seed=0):
    """Float32 points (as the PLY clouds hold them) with every class id and the extreme values."""
    rng = np.random.default_rng(seed)
    xyz = (np.asarray(centre) + size * (rng.random((n, 3)) - 0.5)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    rgb[0], rgb[1] = 0, 255
    labels = (np.arange(n) % NUM_CLASSES).astype(np.uint8)
    extra = {"votes": rng.integers(0, 40, n).astype(np.uint16),
             "agreement": rng.random(n).astype(np.float32),
             "ambiguous": rng.random(n) < 0.1}
    extra["votes"][:2] = 0, np.iinfo(np.uint16).max
    return xyz, rgb, labels, extra


def assert_same_points(las, xyz, rgb, labels, extra):
    """laspy's view of a file against what was written."""
    assert (las.header.version.major, las.header.version.minor) == (1, 4)
    assert las.header.point_format.id in (7, 8)
    assert las.header.point_count == len(xyz)
    scale = las.header.scales
    assert np.all(scale == scale[0]) and np.log10(scale[0]) == round(np.log10(scale[0]))
    error = np.abs(np.stack([las.x, las.y, las.z], axis=1) - xyz.astype(np.float64))
    assert error.max() <= 0.5 * scale[0] * (1 + 1e-6)
    np.testing.assert_array_equal(np.stack([las.red, las.green, las.blue], axis=1), rgb.astype(np.uint16) * 257)
    np.testing.assert_array_equal(las.classification, [CONTRACT_CODE[int(i)] for i in labels])
    extra_bytes = {dim.name: dim for dim in las.point_format.extra_dimensions}
    assert set(extra_bytes) == set(extra)
    assert las.point_format.dimension_by_name("votes").dtype == np.uint16
    assert all(dim.description for dim in extra_bytes.values())
    for name, values in extra.items():
        np.testing.assert_array_equal(las[name], values, err_msg=name)


def test_las_round_trip_with_laspy(tmp_path):
    xyz, rgb, labels, extra = labelled_cloud()
    write_las(tmp_path / "cloud.las", xyz, rgb, labels, extra, DESCRIPTIONS)
    las = laspy.read(tmp_path / "cloud.las")
    assert not las.header.are_points_compressed
    assert_same_points(las, xyz, rgb, labels, extra)
    assert las.point_format.dimension_by_name("votes").description == "views that voted"

    lookups = [vlr for vlr in las.header.vlrs if (vlr.user_id, vlr.record_id) == ("LASF_Spec", 0)]
    assert len(lookups) == 1
    entries = list(struct.iter_unpack("<B15s", lookups[0].record_data_bytes()))
    assert len(entries) == 256  # the spec's 256 entries of 16 bytes
    names = {code: description.rstrip(b"\0").decode("ascii") for code, description in entries}
    assert {names[CONTRACT_CODE[i]] for i in range(NUM_CLASSES)} == set(CLASS_NAMES)
    assert all(names[CONTRACT_CODE[i]] == CLASS_NAMES[i] for i in range(NUM_CLASSES))

    cloud = read_las(tmp_path / "cloud.las")
    np.testing.assert_allclose(cloud.xyz, xyz, atol=las.header.scales[0])
    np.testing.assert_array_equal(cloud.rgb, rgb)
    np.testing.assert_array_equal(cloud.labels, labels)
    assert cloud.labels.dtype == np.uint8 and cloud.rgb.dtype == np.uint8
    for name, values in extra.items():
        np.testing.assert_array_equal(cloud.extra[name], values, err_msg=name)


@pytest.mark.skipif(not LAZ_AVAILABLE, reason="no LAZ backend (lazrs) installed")
def test_laz_round_trip(tmp_path):
    xyz, rgb, labels, extra = labelled_cloud()
    write_las(tmp_path / "cloud.laz", xyz, rgb, labels, extra, DESCRIPTIONS)
    las = laspy.read(tmp_path / "cloud.laz")
    assert las.header.are_points_compressed
    assert_same_points(las, xyz, rgb, labels, extra)


@pytest.mark.parametrize("centre, size", [((1e4, 1e4, 0.0), 1e-3), ((0.0, 0.0, 0.0), 1e5), ((5.0, 5.0, 5.0), 0.0)])
def test_the_scale_keeps_float32_precision_at_any_extent(tmp_path, centre, size):
    """Rounding to the LAS grid moves a point by less than float32's own spacing at the cloud's
    largest coordinate, and the grid fits int32, whatever the unit and extent."""
    xyz, rgb, labels, extra = labelled_cloud(n=50, centre=centre, size=size)
    write_las(tmp_path / "cloud.las", xyz, rgb, labels)
    cloud = read_las(tmp_path / "cloud.las")
    spacing = np.spacing(np.abs(xyz).max())
    assert np.abs(cloud.xyz - xyz.astype(np.float64)).max() <= spacing / 6


def test_ids_outside_the_class_table_are_refused(tmp_path):
    xyz, rgb, labels, _ = labelled_cloud(n=10)
    labels[3] = NUM_CLASSES
    with pytest.raises(ValueError, match="outside the class table"):
        write_las(tmp_path / "cloud.las", xyz, rgb, labels)


def test_the_final_dense_labels_are_written_as_las_too(tmp_path):
    from tasks.geometry import LabelGeometry
    from tasks.label_transfer import LabelledClouds, TransferResult, vote_columns, write_result
    xyz, rgb, labels, extra = labelled_cloud(n=300)
    result = TransferResult(labels, extra["votes"], extra["agreement"], extra["ambiguous"])
    dense = {**vote_columns(result), "margin": extra["agreement"] / 2, "entropy": extra["agreement"] * 3,
             "label_votes": labels[::-1].copy(), "ambiguous_votes": extra["ambiguous"][::-1].copy()}
    write_result(tmp_path, "dense", xyz.astype(np.float64) + 1e-4, rgb, dense, las=True)  # float64 in, as MVS's
    write_result(tmp_path, "sparse", xyz, rgb, vote_columns(result))
    transferred = LabelledClouds(tmp_path)
    assert transferred.las_path("dense") == tmp_path / LabelGeometry.publishes["dense_labeled_las"]
    ply = transferred.cloud("dense")
    las = laspy.read(transferred.las_path("dense"))
    assert_same_points(las, ply_xyz(ply), rgb, ply["label"], {k: v for k, v in dense.items() if k != "label"})
    assert transferred.las_path("dense").with_suffix(".laz").is_file() == LAZ_AVAILABLE
    assert not transferred.las_path("sparse").exists(), "the contract's LAS is of the dense cloud only"
    np.testing.assert_array_equal(transferred.las("dense").labels, transferred.labels("dense"))


def test_every_column_description_fits_las_extra_bytes():
    """LAS keeps an extra dimension's description in 32 bytes: a longer one fails the stage's write."""
    from tasks.label_transfer import LABEL_COLUMNS, POINT_LABEL_DESCRIPTIONS
    assert set(POINT_LABEL_DESCRIPTIONS) == set(LABEL_COLUMNS) - {"label"}
    assert all(len(text.encode()) <= 32 for text in POINT_LABEL_DESCRIPTIONS.values())
