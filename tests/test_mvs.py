"""MVS core on a known-geometry scene: textured planes rendered exactly into a few cameras.

The scene is a wall (z = 10, "building") with a smaller panel in front of it (z = 8,
"obstacle"), seen by cameras on a horizontal line at z = 0 that look at the wall. Images are
rendered by intersecting every pixel ray with the planes (nearest hit wins) and sampling a
smooth random texture, so depths, labels and visibility are known exactly.
"""
from __future__ import annotations

import numpy as np
import pytest

from data.cameras import CameraSet
from data.classes import CLASS_ID
from tasks.mvs.backends.sgbm import SGBMSettings, compute_depth_map
from tasks.mvs.depth import refused_by_label
from tasks.mvs.core import PER_VIEW_STATS, MVSParams, run_mvs, view_figures
from tasks.mvs.fusion import FusionSettings, WorldMaps, fuse_depth_maps, fuse_depth_maps_colmap
from tasks.mvs.views import ViewSelection, depth_range, select_neighbours

W, H = 320, 240
F = 300.0


def _texture(rng, size):
    import cv2
    tex = np.zeros((size, size), np.float32)
    for sigma, weight in ((1.5, 1.0), (4.0, 1.0), (12.0, 0.7)):
        noise = rng.standard_normal((size, size)).astype(np.float32)
        layer = cv2.GaussianBlur(noise, (0, 0), sigma)
        tex += weight * layer / layer.std()
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    rgb = np.stack([tex, 0.6 * tex + 0.2, 1.0 - 0.5 * tex], axis=-1)
    return (rgb * 255).astype(np.uint8)


class Plane:
    def __init__(self, origin, e1, e2, extent, texture, label, texel):
        self.origin = np.asarray(origin, float)
        self.e1, self.e2 = np.asarray(e1, float), np.asarray(e2, float)
        self.normal = np.cross(self.e1, self.e2)
        self.extent = extent
        self.texture = texture
        self.label = label
        self.texel = texel              # metres per texture pixel

    def distance(self, X):
        """Distance of points to the plane rectangle's supporting plane, inf outside the rectangle."""
        rel = X - self.origin
        a, b = rel @ self.e1, rel @ self.e2
        inside = (a >= -0.05) & (a <= self.extent[0] + 0.05) & (b >= -0.05) & (b <= self.extent[1] + 0.05)
        return np.where(inside, np.abs(rel @ self.normal), np.inf)


def _look_at(C, target):
    z = np.asarray(target, float) - C
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return np.concatenate([R, (-R @ C)[:, None]], axis=1)


def _cameras(centres, targets):
    n = len(centres)
    K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]])
    poses = np.stack([_look_at(np.asarray(c, float), t) for c, t in zip(centres, targets)])
    return CameraSet([f"{k:04d}" for k in range(n)], np.repeat(K[None], n, 0), np.zeros((n, 5)), poses,
                     np.full(n, W), np.full(n, H))


def _render(cameras, planes):
    """Images, label maps and exact depth maps of the planes in every camera."""
    import cv2
    images, labels, depths = [], [], []
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    for k in range(len(cameras)):
        K, R = cameras.K[k], cameras.R[k]
        C = cameras.centers[k]
        rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        rays_w = rays_c @ R                     # R^T ray
        best = np.full((H, W), np.inf)
        image = np.zeros((H, W, 3), np.uint8)
        label = np.zeros((H, W), np.uint8)
        for plane in planes:
            denom = rays_w @ plane.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = ((plane.origin - C) @ plane.normal) / denom      # depth along z = 1 ray
            P = C + rays_w * lam[..., None]
            rel = P - plane.origin
            a, b = rel @ plane.e1, rel @ plane.e2
            hit = (lam > 0) & (a >= 0) & (a <= plane.extent[0]) & (b >= 0) & (b <= plane.extent[1]) & (lam < best)
            colour = cv2.remap(plane.texture, (a / plane.texel - 0.5).astype(np.float32),
                               (b / plane.texel - 0.5).astype(np.float32), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)
            image[hit] = colour[hit]
            label[hit] = plane.label
            best[hit] = lam[hit]
        depths.append(np.where(np.isfinite(best), best, 0.0).astype(np.float32))
        images.append(image)
        labels.append(label)
    return images, labels, depths


def _sparse(cameras, depths, rng, n=400):
    """Sparse points: random visible surface pixels of every view, with all views that see them."""
    xyz = []
    for k in range(len(cameras)):
        r = rng.integers(0, H, n)
        c = rng.integers(0, W, n)
        d = depths[k][r, c]
        ok = d > 0
        K = cameras.K[k]
        Xc = np.stack([(c[ok] + 0.5 - K[0, 2]) / K[0, 0], (r[ok] + 0.5 - K[1, 2]) / K[1, 1],
                       np.ones(ok.sum())], 1) * d[ok, None]
        xyz.append((Xc - cameras.t[k]) @ cameras.R[k])
    xyz = np.concatenate(xyz)
    point_index, camera_index = [], []
    for k in range(len(cameras)):
        uv, z = cameras.project(k, xyz)
        c, r = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (z > 0) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        vis = np.zeros(len(xyz), bool)
        vis[inside] = np.abs(depths[k][r[inside], c[inside]] - z[inside]) < 0.01 * z[inside]
        point_index.append(np.flatnonzero(vis))
        camera_index.append(np.full(vis.sum(), k))
    return xyz, np.concatenate(point_index), np.concatenate(camera_index)


def build_scene():
    rng = np.random.default_rng(7)
    wall = Plane((-8, -6, 10), (1, 0, 0), (0, 1, 0), (16, 12), _texture(rng, 800), CLASS_ID["building"], 0.02)
    panel = Plane((-1.5, -1, 8), (1, 0, 0), (0, 1, 0), (3, 2), _texture(rng, 300), CLASS_ID["obstacle"], 0.01)
    planes = [wall, panel]
    centres = [(-2.0, 0, 0), (-1.0, 0, 0), (0.0, 0, 0), (1.0, 0, 0), (2.0, 0, 0)]
    cameras = _cameras(centres, [(0, 0, 10)] * len(centres))
    images, labels, depths = _render(cameras, planes)
    xyz, point_index, camera_index = _sparse(cameras, depths, rng)
    return dict(planes=planes, cameras=cameras, images=images, labels=labels, depths=depths,
                xyz=xyz, point_index=point_index, camera_index=camera_index)


@pytest.fixture(scope="module")
def scene():
    return build_scene()


def _on_planes(planes, X):
    return np.min(np.stack([p.distance(X) for p in planes]), axis=0)


def _rel_depth_error(result_depth, truth):
    ok = (result_depth > 0) & (truth > 0)
    return np.abs(result_depth[ok] - truth[ok]) / truth[ok], ok


def test_neighbours_prefer_wide_enough_baselines():
    # cameras on a line looking at a wall 10 m away, plus one that only moves forward
    centres = [(-3.0, 0, 0), (-1.5, 0, 0), (0.0, 0, 0), (0.2, 0, 0), (1.5, 0, 0), (3.0, 0, 0),
               (0.0, 0, 4.0), (30.0, 0, 10.0)]
    targets = [(0, 0, 10)] * 7 + [(0, 0, 10)]
    cameras = _cameras(centres, targets)
    rng = np.random.default_rng(1)
    xyz = np.stack([rng.uniform(-3, 3, 500), rng.uniform(-2, 2, 500), np.full(500, 10.0)], 1)
    point_index = np.tile(np.arange(500), len(centres))
    camera_index = np.repeat(np.arange(len(centres)), 500)
    nb = select_neighbours(cameras, xyz, point_index, camera_index,
                           ViewSelection(n_neighbours=2, min_angle_deg=4.0, max_angle_deg=40.0, ideal_angle_deg=15.0))
    # from the centre: the 1.5 m neighbours (8.5 deg) lose to the 3 m ones (16.7 deg); the 0.2 m
    # one is below min_angle, the forward one tilts the rectification, the far one is > 40 deg
    assert sorted(nb[2]) == [0, 5]
    assert 3 not in nb[2] and 6 not in nb[2] and 7 not in nb[2]
    assert 6 not in sum(nb, [])
    assert all(i not in n for i, n in enumerate(nb))
    # the camera at 0.2 m still finds partners on both sides
    assert len(nb[3]) == 2
    dmin, dmax = depth_range(cameras, 2, xyz, point_index, camera_index, margin=0.0, percentiles=(0, 100))
    assert dmin == pytest.approx(10.0, rel=1e-6) and dmax == pytest.approx(10.0, rel=1e-6)


def test_a_neighbour_from_the_other_side_replaces_the_last_of_one_side():
    """Where the best neighbours all lie on one side of the reference, the last gives way to the
    best on the other side (a surface hidden from one side is seen from the other); a reference
    with candidates on one side only keeps its best."""
    # x positions on a line 10 m before a wall: the reference at 0, three to its right, one close on its left
    centres = [(0.0, 0, 0), (1.0, 0, 0), (2.0, 0, 0), (3.0, 0, 0), (-0.8, 0, 0)]
    cameras = _cameras(centres, [(0, 0, 10)] * len(centres))
    rng = np.random.default_rng(3)
    xyz = np.stack([rng.uniform(-3, 3, 500), rng.uniform(-2, 2, 500), np.full(500, 10.0)], 1)
    point_index = np.tile(np.arange(500), len(centres))
    camera_index = np.repeat(np.arange(len(centres)), 500)
    selection = ViewSelection(n_neighbours=3, min_angle_deg=2.0, max_angle_deg=40.0, ideal_angle_deg=15.0)
    nb = select_neighbours(cameras, xyz, point_index, camera_index, selection)
    # by score (wider is better up to 15 degrees): 3, 2, 1, then the left one at 4.6 degrees
    assert nb[0] == [3, 2, 4]
    # camera 3 (the right end) has every candidate on its left: its best three (2, 1 m away, scores least)
    assert sorted(nb[3]) == [0, 1, 4]


def test_the_triangulation_angle_floor_drops_what_the_angle_says():
    """`_drop_narrow_angles` drops exactly the depths whose angle at the point between the two
    centres, computed from the vectors themselves, is below the floor."""
    from data.cameras import image_rays
    from tasks.mvs.backends.sgbm import _drop_narrow_angles
    from tasks.mvs.views import angle_deg
    cameras = _cameras([(0.0, 0, 0), (0.7, 0.2, -0.3)], [(0, 0, 10), (0, 0, 10)])
    rays = image_rays(cameras, 0, H, W)
    rng = np.random.default_rng(5)
    depth = rng.uniform(1.0, 60.0, (H, W))
    depth[rng.random((H, W)) < 0.2] = np.nan
    X = rays * depth[..., None]
    C = cameras.R[0] @ (cameras.centers[1] - cameras.centers[0])
    angle = angle_deg(-X.reshape(-1, 3), C - X.reshape(-1, 3)).reshape(H, W)
    for floor in (1.0, 3.0):
        dropped = depth.copy()
        _drop_narrow_angles(dropped, 0, 1, cameras, rays, floor)
        near_floor = np.abs(angle - floor) < 1e-6               # rounding may decide these either way
        expected = np.isnan(depth) | (angle < floor)
        assert 0.05 < np.mean(expected & ~np.isnan(depth)) < 0.95
        np.testing.assert_array_equal(np.isnan(dropped)[~near_floor], expected[~near_floor])


def test_masked_pixels_are_not_matched_and_the_rest_is_as_before(scene):
    """A pair's canvas holds the reference's unmasked pixels: masking the top half of the image
    leaves those rows out of SGBM's canvas, gives them no depth, counts them as removed by mask,
    and leaves the depths of the unmasked rows (nearly) as the unmasked image gives them."""
    cams = scene["cameras"]
    sparse = (scene["xyz"], scene["point_index"], scene["camera_index"])
    masks = [None] * len(cams)
    masks[2] = np.zeros((H, W), bool)
    masks[2][:H // 2] = True
    whole = compute_depth_map(2, [1, 3], cams, scene["images"], None, None, SGBMSettings(), sparse=sparse)
    half = compute_depth_map(2, [1, 3], cams, scene["images"], masks, None, SGBMSettings(), sparse=sparse)
    for full_pair, masked_pair in zip(whole.stats["pair_info"], half.stats["pair_info"]):
        assert masked_pair["canvas"][1] < 0.6 * full_pair["canvas"][1]       # rows
    assert not half.depth[:H // 2].any()
    assert half.stats["removed_by_mask_reference"] == 2 * masks[2].sum()    # each pair's masked pixels
    both = (whole.depth[H // 2:] > 0) & (half.depth[H // 2:] > 0)
    assert both.mean() > 0.6
    assert both.sum() > 0.97 * (whole.depth[H // 2:] > 0).sum()
    rel = np.abs(half.depth[H // 2:][both] - whole.depth[H // 2:][both]) / whole.depth[H // 2:][both]
    assert np.mean(rel < 0.002) > 0.99


def test_threads_change_nothing(scene, monkeypatch):
    """Depth maps computed several views at once, and fusion checking several views at once, give
    what one at a time gives, bit for bit."""
    import tasks.mvs.backends.sgbm as sgbm
    import tasks.mvs.fusion as fusion
    sparse = (scene["xyz"], scene["point_index"], scene["camera_index"])
    params = MVSParams(max_image_size=200)
    run = lambda: run_mvs(scene["cameras"], scene["images"], None, scene["labels"], *sparse, params)
    monkeypatch.setattr(sgbm, "VIEW_THREADS", 3)
    monkeypatch.setattr(fusion, "FUSION_THREADS", 3)
    threaded = run()
    monkeypatch.setattr(sgbm, "VIEW_THREADS", 1)
    monkeypatch.setattr(fusion, "FUSION_THREADS", 1)
    alone = run()
    assert len(alone) > 10_000
    for field in ("xyz", "rgb", "normals", "support"):
        np.testing.assert_array_equal(getattr(threaded, field), getattr(alone, field))


def test_depth_map_lies_on_the_planes(scene):
    cams = scene["cameras"]
    params = SGBMSettings()
    nb = select_neighbours(cams, scene["xyz"], scene["point_index"], scene["camera_index"],
                           ViewSelection(n_neighbours=2))
    assert sorted(nb[2]) == [0, 4]
    res = compute_depth_map(2, nb[2], cams, scene["images"], [None] * 5, scene["labels"], params,
                            sparse=(scene["xyz"], scene["point_index"], scene["camera_index"]))
    err, ok = _rel_depth_error(res.depth, scene["depths"][2])
    assert ok.mean() > 0.6, ok.mean()                      # most of the image gets a depth
    assert np.median(err) < 0.002
    assert res.stats["pairs"] == 2
    # depths both pairs agree on, and lone ones the neighbour's image confirms, are right; the lone
    # depths left marked for fusion are mostly wrong (confirmation tells them apart)
    both = (res.partner[ok] == -1)
    assert both.mean() > 0.8 and np.mean(err[both] < 0.01) > 0.99
    assert np.mean(err[~both] < 0.01) < 0.5 and res.stats["lone_pair_confirmed"] > 0
    assert set(np.unique(res.partner[ok])) <= {-1, *nb[2]} 
    assert res.stats["lone_pair_pixels"] - res.stats["lone_pair_confirmed"] == (~both).sum()
    assert np.all(res.partner[res.depth == 0] == -1)
    # normals of the fronto-parallel planes face the camera
    n = res.normals[res.depth > 0]
    assert np.median(n[:, 2]) < -0.95
    assert np.all(res.normals[res.depth == 0] == 0)


def test_neighbour_on_the_left_and_distortion(scene):
    """A single pair whose neighbour lies to the left, with distorted cameras, still works."""
    cams = scene["cameras"]
    import cv2
    dist = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])
    images = []
    K = cams.K_opencv(0)
    # distort the rendered images: sample the pinhole image at the undistorted positions
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pts = cv2.undistortPoints(np.stack([u.ravel(), v.ravel()], 1).reshape(-1, 1, 2), K, dist, P=K,
                              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)).reshape(H, W, 2)
    for img in scene["images"]:
        images.append(cv2.remap(img, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                                cv2.INTER_LINEAR))
    dcams = CameraSet(cams.names, cams.K, np.repeat(dist[None], len(cams), 0), cams.cam_from_world,
                      cams.widths, cams.heights)
    res = compute_depth_map(3, [1], dcams, images, None, None, SGBMSettings(), depth_range_i=(6.0, 14.0))
    # truth in the distorted camera: depth at the undistorted pixel of the pinhole render
    truth = cv2.remap(scene["depths"][3], pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32),
                      cv2.INTER_NEAREST)
    err, ok = _rel_depth_error(res.depth, truth)
    assert ok.mean() > 0.4, ok.mean()
    assert np.median(err) < 0.003
    assert np.mean(err < 0.01) > 0.95


def test_fused_points_on_planes_and_masked_region_empty(scene):
    cams, planes = scene["cameras"], scene["planes"]
    # mask a world rectangle on the wall (like sky) in every view: x in [3, 6], y in [-5, -2]
    masks = []
    for k in range(len(cams)):
        K, C = cams.K[k], cams.centers[k]
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        rays_w = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ cams.R[k]
        P = C + rays_w * ((10 - C[2]) / rays_w[..., 2])[..., None]
        masks.append((P[..., 0] >= 3) & (P[..., 0] <= 6) & (P[..., 1] >= -5) & (P[..., 1] <= -2))
    cloud = run_mvs(cams, scene["images"], masks, scene["labels"], scene["xyz"], scene["point_index"],
                    scene["camera_index"], MVSParams())
    assert len(cloud) > 50_000
    d = _on_planes(planes, cloud.xyz.astype(np.float64))
    # 8-10 m away, disparities of 30-60 px: 1 % of depth is 10 cm
    assert np.mean(d < 0.10) > 0.99
    assert np.mean(d < 0.03) > 0.93                     # measured 0.939 (0.95+ before two-view points)
    assert np.median(d) < 0.01
    X = cloud.xyz
    inside = (X[:, 0] > 3.05) & (X[:, 0] < 5.95) & (X[:, 1] > -4.95) & (X[:, 1] < -2.05)
    assert (inside & (np.abs(X[:, 2] - 10) < 0.1)).sum() == 0     # nothing of the masked surface
    st = cloud.stats
    assert st["removed_by_mask"] > 0
    assert 0 < st["removed_by_mask_pct"] < 100
    assert st["removed_by_mask_pct"] == pytest.approx(100 * st["removed_by_mask"] / st["valid_depth_estimates"])
    assert cloud.rgb.dtype == np.uint8 and cloud.normals.shape == cloud.xyz.shape
    assert np.all(cloud.support >= 2)
    import json
    json.dumps(cloud.stats)                               # plain types, ready for stage.json


def test_label_mismatch_rejects_depths(scene):
    cams = scene["cameras"]
    labels = [lab.copy() for lab in scene["labels"]]
    # neighbour 0 calls the whole panel "window" while the reference says "obstacle"
    labels[0][labels[0] == CLASS_ID["obstacle"]] = CLASS_ID["window"]
    panel_ref = scene["labels"][2] == CLASS_ID["obstacle"]
    args = (2, [0, 4], cams, scene["images"], None)
    sparse = (scene["xyz"], scene["point_index"], scene["camera_index"])
    on = compute_depth_map(*args, labels, SGBMSettings(label_check=True, min_consistent_pairs=2), sparse=sparse)
    off = compute_depth_map(*args, labels, SGBMSettings(label_check=False, min_consistent_pairs=2), sparse=sparse)
    assert on.stats["rejected_by_label"] > 0.5 * panel_ref.sum()
    assert off.stats["rejected_by_label"] == 0
    assert (off.depth[panel_ref] > 0).mean() > 0.5
    # where both pairs see the panel, neighbour 4 and the reference outvote neighbour 0, and pair
    # 4's depth stands alone: kept as a lone pair's, which fusion asks one more view to confirm
    # (unless its partner's image confirms it, `lone_min_ncc`); the wall keeps depths both pairs
    # agree on
    panel_kept = panel_ref & (on.depth > 0)
    assert panel_kept.sum() > 0.9 * panel_ref.sum()
    assert set(np.unique(on.partner[panel_kept]).tolist()) <= {-1, 0, 4}   # lone or confirmed by its image
    assert (on.partner[panel_kept] == 0).mean() < 0.01                      # neighbour 0 only where 4 saw nothing
    both = panel_kept & (off.depth > 0)
    assert np.median(np.abs(on.depth[both] / off.depth[both] - 1)) < 0.005
    wall_ref = scene["labels"][2] == CLASS_ID["building"]
    assert (on.depth[wall_ref] > 0).mean() > 0.5 and (on.partner[wall_ref & (on.depth > 0)] == -1).mean() > 0.5
    # unlabeled pixels are never rejected
    unl = [np.zeros_like(lab) for lab in labels]
    res = compute_depth_map(*args, unl, SGBMSettings(), sparse=sparse)
    assert res.stats["rejected_by_label"] == 0


def test_fusion_requires_agreeing_views(scene):
    cams = scene["cameras"]
    depths = [d.copy() for d in scene["depths"]]
    normals = [np.zeros(d.shape + (3,), np.float32) for d in depths]
    # a bogus blob in view 1 that no other view confirms
    depths[1][10:40, 10:40] = 3.0
    cloud = fuse_depth_maps(cams, depths, normals, scene["images"], scene["labels"], FusionSettings(min_views=2))
    d = _on_planes(scene["planes"], cloud.xyz.astype(np.float64))
    assert np.all(d < 1e-3)
    # exact depths: every point lies on a plane and duplicates are merged (fewer points than pixels)
    assert len(cloud) < 0.6 * sum((dd > 0).sum() for dd in scene["depths"])
    assert cloud.stats["rejected_by_views"] >= 900


def test_the_label_check_refuses_a_class_unless_the_other_views_outvote_the_reference():
    B, W, D = CLASS_ID["building"], CLASS_ID["window"], CLASS_ID["door"]
    reference = np.array([B, B, W, 0, B], np.uint8)
    observations = [(np.array([0, 1, 2, 3, 4]), np.array([B, W, B, W, W], np.uint8)),
                    (np.array([0, 1, 2, 4]), np.array([B, B, B, D], np.uint8)),
                    (np.array([1, 2]), np.array([B, B], np.uint8))]
    refused = refused_by_label(reference, observations)
    # item 1: one window against three buildings; item 2: three buildings outvote the reference's
    # window; item 3: the reference is unlabelled; item 4: window and door, one each, tie the reference
    assert [r.tolist() for r in refused] == [[False, True, False, False, True], [False, False, False, True],
                                             [False, False]]


def test_a_reference_wrong_in_a_blob_keeps_its_depths_where_its_neighbours_agree(scene):
    """Per-view label noise: the reference's map is wrong in a stripe its four neighbours get right."""
    cams = scene["cameras"]
    labels = [lab.copy() for lab in scene["labels"]]
    stripe = np.zeros(labels[2].shape, bool)
    stripe[:, 100:180] = True
    labels[2][stripe] = CLASS_ID["vegetation"]
    sparse = (scene["xyz"], scene["point_index"], scene["camera_index"])
    args = (2, [0, 1, 3, 4], cams, scene["images"], None)
    clean = compute_depth_map(*args, scene["labels"], SGBMSettings(), sparse=sparse)
    noisy = compute_depth_map(*args, labels, SGBMSettings(), sparse=sparse)
    assert (noisy.depth[stripe] > 0).mean() >= 0.97 * (clean.depth[stripe] > 0).mean() > 0.5
    # one neighbour against the reference is a tie: the depth is left to fusion, where more views vote
    lone = compute_depth_map(2, [1], cams, scene["images"], None, labels, SGBMSettings(), sparse=sparse)
    assert (lone.depth[stripe] > 0).mean() > 0.9 and lone.stats["rejected_by_label"] == 0


def test_fusion_outvotes_each_views_own_wrong_stripe(scene):
    """Every view wrong in a stripe of its own: each keeps the support of the views that are right."""
    cams = scene["cameras"]
    normals = [np.zeros(d.shape + (3,), np.float32) for d in scene["depths"]]
    settings = FusionSettings(min_views=4)
    clean = fuse_depth_maps(cams, scene["depths"], normals, scene["images"], scene["labels"], settings)
    labels = [lab.copy() for lab in scene["labels"]]
    for k, lab in enumerate(labels):
        lab[:, k * lab.shape[1] // 5:(k + 1) * lab.shape[1] // 5] = CLASS_ID["vegetation"]
    noisy = fuse_depth_maps(cams, scene["depths"], normals, scene["images"], labels, settings)
    assert noisy.stats["rejected_by_label"] > 0
    # as many points as the clean maps give (a refused view's pixels are consumed, not points again)
    assert 0.97 * len(clean) <= len(noisy) <= 1.03 * len(clean)
    assert noisy.support.min() >= 4
    # two views alone, their labels apart in a stripe: a tie, and fusion refuses it
    two = [[1], [0]] + [[]] * (len(cams) - 2)
    pair = fuse_depth_maps(cams, scene["depths"], normals, scene["images"], labels, FusionSettings(min_views=2),
                           candidates=two)
    free = fuse_depth_maps(cams, scene["depths"], normals, scene["images"], labels,
                           FusionSettings(min_views=2, label_check=False), candidates=two)
    assert pair.stats["rejected_by_label"] > 0 and len(pair) < 0.7 * len(free)


def test_world_maps_are_the_whole_maps_rows_with_rays_once_per_camera(scene):
    """Fusion's world points and normals, computed per pixel where asked, are the rows of the
    whole maps it used to hold for every view; the rays are kept once per distinct camera."""
    from data.cameras import image_rays
    cams, depths = scene["cameras"], scene["depths"]
    rng = np.random.default_rng(4)
    normals = [rng.normal(size=d.shape + (3,)).astype(np.float32) for d in depths]
    world = WorldMaps(cams, depths, normals)
    for k in range(len(cams)):
        whole = (image_rays(cams, k, H, W) * depths[k][..., None] - cams.t[k]) @ cams.R[k]
        pixels = rng.choice(H * W, 500, replace=False)
        # the same float64 arithmetic, in another order (cv2.transform: R^T x - R^T t)
        np.testing.assert_allclose(world.points(k, pixels), whole.reshape(-1, 3)[pixels], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(world.normals(k, pixels), (normals[k] @ cams.R[k]).reshape(-1, 3)[pixels],
                                   rtol=1e-12, atol=1e-12)
    assert len(world._rays) == 1  # one camera shared by every view
    other = CameraSet(cams.names, cams.K.copy(), cams.dist.copy(),
                      cams.cam_from_world, cams.widths, cams.heights)
    other.K[1, 0, 0] += 1.0
    distinct = WorldMaps(other, depths, normals)
    for k in range(len(cams)):
        distinct.points(k, np.arange(10))
    assert len(distinct._rays) == 2


def test_fusion_does_not_count_a_lone_pair_twice(scene):
    """Depths that one stereo pair alone gave, in both of its views, are one measurement: they do
    not confirm each other, and a lone depth needs one more view than min_views."""
    cams = scene["cameras"]
    empty = np.zeros_like(scene["depths"][0])
    normals = [np.zeros(d.shape + (3,), np.float32) for d in scene["depths"]]
    depths = [empty, scene["depths"][1], scene["depths"][2], empty, empty]
    lone = [None, np.full(empty.shape, 2, np.int16), np.full(empty.shape, 1, np.int16), None, None]
    fuse = lambda depths, partners: fuse_depth_maps(cams, depths, normals, scene["images"], None,  # noqa: E731
                                                    FusionSettings(min_views=2), partners=partners)
    assert len(fuse(depths, None)) > 10_000                  # unmarked, the two views confirm each other
    assert len(fuse(depths, lone)) == 0
    # a third view that both pairs agreed on confirms them
    depths[3] = scene["depths"][3]
    lone[3] = np.full(empty.shape, -1, np.int16)
    cloud = fuse(depths, lone)
    assert len(cloud) > 10_000 and np.all(_on_planes(scene["planes"], cloud.xyz.astype(np.float64)) < 1e-3)


def test_sparse_camera_sets_fall_back_to_wider_pairs():
    # four cameras 25 degrees apart around a wall: nothing within max_angle, all within the fallback
    angles = np.radians([-37.5, -12.5, 12.5, 37.5])
    centres = [(20 * np.sin(a), 0.0, 10 - 20 * np.cos(a)) for a in angles]
    cameras = _cameras(centres, [(0, 0, 10)] * 4)
    rng = np.random.default_rng(2)
    xyz = np.stack([rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), np.full(300, 10.0)], 1)
    point_index = np.tile(np.arange(300), 4)
    camera_index = np.repeat(np.arange(4), 300)
    strict = select_neighbours(cameras, xyz, point_index, camera_index,
                               ViewSelection(n_neighbours=2, max_angle_deg=20.0, fallback_max_angle_deg=20.0))
    assert strict == [[], [], [], []]
    nb = select_neighbours(cameras, xyz, point_index, camera_index,
                           ViewSelection(n_neighbours=2, max_angle_deg=20.0, fallback_max_angle_deg=40.0))
    assert sorted(nb[1]) == [0, 2]
    assert nb[0] == [1]                                   # 50 degrees to camera 2 is too wide


def test_depth_range_ignores_points_at_infinity(scene):
    cams = scene["cameras"]
    xyz = np.concatenate([scene["xyz"], [[0.0, 0.0, 1e5]]])             # a "cloud" feature
    far = len(xyz) - 1
    point_index = np.concatenate([scene["point_index"], [far, far]])
    camera_index = np.concatenate([scene["camera_index"], [2, 3]])
    dmin, dmax = depth_range(cams, 2, xyz, point_index, camera_index, percentiles=(0, 100), margin=0.0)
    assert 7.5 < dmin < 8.5 and 9.5 < dmax < 11.0


def test_views_a_few_at_a_time_give_what_all_in_memory_give(scene):
    """Depth maps of a block of views equal those computed with every view, and fusion from views
    loaded on demand, two held at a time (each loaded again as it is asked for), equals fusion
    from lists: what lets MVS run in blocks and fuse without holding the survey."""
    from tasks.mvs.core import ViewArrays, fuse_views, plan_views, scaled_view, view_depth_maps
    cams = scene["cameras"]
    sparse = (scene["xyz"], scene["point_index"], scene["camera_index"])
    params = MVSParams(max_image_size=200)
    plan = plan_views(cams, sparse, params)
    inputs = [scaled_view(plan.cameras, k, scene["images"][k], None, scene["labels"][k]) for k in range(len(cams))]
    every = view_depth_maps(plan, None, inputs, sparse, params)
    loads = []
    lazy = ViewArrays(len(cams), lambda k: loads.append(k) or inputs[k])
    block = plan_views(cams, sparse, params, views=[3, 1])  # neighbours of these two only
    assert [block.neighbours[k] for k in (3, 1)] == [plan.neighbours[k] for k in (3, 1)]
    assert all(block.neighbours[k] is None for k in range(len(cams)) if k not in (3, 1))
    some = view_depth_maps(block, [3, 1], lazy, sparse, params)
    assert set(loads) <= {3, 1, *plan.neighbours[3], *plan.neighbours[1]} and len(loads) == len(set(loads))
    for k, result in zip([3, 1], some):
        np.testing.assert_array_equal(result.depth, every[k].depth)
        np.testing.assert_array_equal(result.normals, every[k].normals)
    assert all(r.depth.any() for r in every)
    lists = fuse_views(plan, [r.depth for r in every], [r.normals for r in every], [v["image"] for v in inputs],
                       [v["label"] for v in inputs], [r.partner for r in every], sparse, params)
    loads.clear()
    held = ViewArrays(len(cams), lambda k: loads.append(k) or {
        "depth": every[k].depth, "normals": every[k].normals, "partner": every[k].partner,
        "image": inputs[k]["image"], "label": inputs[k]["label"]}, capacity=2)
    lazy_cloud = fuse_views(plan, held.column("depth"), held.column("normals"), held.column("image"),
                            held.column("label"), held.column("partner"), sparse, params)
    assert len(loads) > len(cams)  # views were let go and loaded again
    assert len(lists) > 10_000
    for field in ("xyz", "rgb", "normals", "support"):
        np.testing.assert_array_equal(getattr(lazy_cloud, field), getattr(lists, field))


def test_run_mvs_downscales_and_checks_sizes(scene):
    cams = scene["cameras"]
    args = (scene["xyz"], scene["point_index"], scene["camera_index"])
    cloud = run_mvs(cams, scene["images"], None, None, *args, MVSParams(max_image_size=200))
    assert cloud.stats["scale"] == pytest.approx(200 / W)
    assert len(cloud) > 10_000
    d = _on_planes(scene["planes"], cloud.xyz.astype(np.float64))
    assert np.mean(d < 0.15) > 0.98
    progress = []
    with pytest.raises(ValueError, match="0001"):
        bad = list(scene["images"])
        bad[1] = bad[1][:, :-10]
        run_mvs(cams, bad, None, None, *args, MVSParams(), progress=lambda *a: progress.append(a))
    assert progress == []


def test_colmap_fusion_backend(scene, tmp_path):
    cams = scene["cameras"]
    normals = []
    for k, d in enumerate(scene["depths"]):
        n = np.zeros(d.shape + (3,), np.float32)
        n[d > 0] = cams.R[k] @ np.array([0.0, 0.0, -1.0])    # the planes face -z in the world
        normals.append(n)
    sparse = (scene["xyz"], scene["point_index"], scene["camera_index"])
    cloud = fuse_depth_maps_colmap(cams, scene["depths"], normals, scene["images"], sparse, workdir=tmp_path)
    assert len(cloud) > 10_000
    d = _on_planes(scene["planes"], cloud.xyz.astype(np.float64))
    assert np.mean(d < 0.01) > 0.99


def _triangulated_sparse(cameras, images, max_gap=2):
    """Sparse points from SIFT matches triangulated with the exact cameras (pairs up to max_gap apart)."""
    import cv2
    sift = cv2.SIFT_create(1500)
    feats = [sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in images]
    matcher = cv2.BFMatcher()
    xyz, point_index, camera_index = [], [], []
    count = 0
    for a in range(len(cameras)):
        for b in range(a + 1, min(len(cameras), a + max_gap + 1)):
            if feats[a][1] is None or feats[b][1] is None:
                continue
            m = matcher.knnMatch(feats[a][1], feats[b][1], k=2)
            good = [x[0] for x in m if len(x) == 2 and x[0].distance < 0.75 * x[1].distance]
            if len(good) < 8:
                continue
            pa = np.array([feats[a][0][g.queryIdx].pt for g in good]) + 0.5
            pb = np.array([feats[b][0][g.trainIdx].pt for g in good]) + 0.5
            X = cv2.triangulatePoints(cameras.K[a] @ cameras.cam_from_world[a],
                                      cameras.K[b] @ cameras.cam_from_world[b], pa.T, pb.T)
            X = (X[:3] / X[3]).T
            ua, za = cameras.project(a, X)
            ub, zb = cameras.project(b, X)
            err = np.maximum(np.linalg.norm(ua - pa, axis=1), np.linalg.norm(ub - pb, axis=1))
            X = X[(za > 0) & (zb > 0) & (err < 1.5)]
            idx = count + np.arange(len(X))
            count += len(X)
            xyz.append(X)
            point_index += [idx, idx]
            camera_index += [np.full(len(X), a), np.full(len(X), b)]
    return np.concatenate(xyz), np.concatenate(point_index), np.concatenate(camera_index)


def test_synthetic_scene_small(tmp_path_factory):
    """The project's synthetic facade, 6 views at 320x240, sky masked: accurate and nearly sky-free."""
    synthetic = pytest.importorskip("scenes.synthetic")
    from data.classes import CLASS_ID
    from data.dataset import Dataset
    from data.io import read_json
    from data.ply import ply_xyz, read_ply
    from scoring.clouds import cloud_scores, inside_box, object_size
    root = tmp_path_factory.mktemp("synthetic_mvs")
    synthetic.generate_scene(root, synthetic.SceneConfig(n_views=6, width=320, height=240))
    ds = Dataset(root)
    cameras = ds.gt_cameras()
    images = [ds.read_image(name)[0] for name in cameras.names]
    labels = [ds.read_labels(name, (320, 240), (320, 240)) for name in cameras.names]
    masks = [lab == CLASS_ID["sky"] for lab in labels]
    xyz, point_index, camera_index = _triangulated_sparse(cameras, images)
    cloud = run_mvs(cameras, images, masks, labels, xyz, point_index, camera_index, MVSParams())
    scene_info = read_json(root / "gt" / "scene.json")
    gt = read_ply(root / "gt" / "points.ply")
    truth = ply_xyz(gt)
    scores = cloud_scores(cloud.xyz.astype(np.float64), truth, 0.01 * object_size(truth, gt["label"]))
    assert scores["accuracy"] > 0.95, scores
    assert scores["fscore"] > 0.5, scores
    above = cloud.xyz[:, 2] > scene_info["bbox_max"][2]                 # sky lies above the box
    assert above.mean() < 0.005
    assert np.mean(~inside_box(cloud.xyz, scene_info["bbox_min"], scene_info["bbox_max"])) < 0.02
    assert cloud.stats["removed_by_mask"] > 0


def test_every_backend_follows_the_loader_contract():
    """Each registered backend names itself, has frozen settings, and sets them through MVS parameters."""
    import dataclasses
    from tasks.mvs import MVS
    from tasks.mvs.backends import BACKENDS, backend
    for name in BACKENDS:
        module = backend(name)
        assert module.NAME == name
        settings = module.Settings()
        assert dataclasses.is_dataclass(settings) and module.Settings.__dataclass_params__.frozen
        fields = {f.name for f in dataclasses.fields(settings)}
        for param, field in module.PARAMETERS.items():
            assert param in MVS.get_param_names() and field in fields, (name, param, field)
    with pytest.raises(ValueError, match="unknown MVS backend 'nope': choose one of sgbm, patchmatch-cuda"):
        backend("nope")


def test_a_backend_plugged_in_by_name_is_fused_like_any(scene, monkeypatch):
    """The seam: a backend module registered by name gives depth maps; fusion and stats are shared.
    This one returns the exact depths, so every fused point lies on the planes."""
    import sys
    import types
    from dataclasses import dataclass
    from tasks.mvs import backends
    from tasks.mvs.depth import DepthResult

    @dataclass(frozen=True)
    class ExactSettings:
        stride: int = 1

    calls = []

    def depth_maps(cameras, images, masks, labels, sparse, neighbours, settings, progress=None):
        calls.append((len(cameras), [len(nb) for nb in neighbours], settings))
        out = []
        for k, d in enumerate(scene["depths"]):
            normals = np.zeros(d.shape + (3,), np.float32)
            normals[d > 0] = (0.0, 0.0, -1.0)
            out.append(DepthResult(d.copy(), normals, {"pairs": 1, "valid": int((d > 0).sum()), "removed_by_mask": 0,
                                                      "rejected_by_label": 0, "depth_pixels": int((d > 0).sum()),
                                                      "seconds": 0.0}))
            if progress is not None:
                progress(k + 1, len(cameras), "exact")
        return out

    module = types.ModuleType("exact_backend")
    module.NAME, module.Settings, module.PARAMETERS = "exact", ExactSettings, {}
    module.check, module.depth_maps = (lambda: None), depth_maps
    monkeypatch.setitem(sys.modules, "exact_backend", module)
    monkeypatch.setitem(backends.BACKENDS, "exact", "exact_backend")
    progress = []
    params = MVSParams(backend="exact", depth=ExactSettings(), max_image_size=0, views=ViewSelection(n_neighbours=2))
    cloud = run_mvs(scene["cameras"], scene["images"], None, scene["labels"], scene["xyz"], scene["point_index"],
                    scene["camera_index"], params, progress=lambda *a: progress.append(a))
    assert calls == [(5, [2] * 5, ExactSettings())]
    assert len(cloud) > 20_000 and cloud.stats["backend"] == "exact"
    assert np.mean(_on_planes(scene["planes"], cloud.xyz.astype(np.float64)) < 0.005) > 0.999
    assert [p[:2] for p in progress] == [(k, 6) for k in range(1, 6)] + [(5, 6), (6, 6)]


def test_run_mvs_refuses_settings_of_another_backend(scene):
    with pytest.raises(ValueError, match="backend 'patchmatch-cuda' takes PatchMatchSettings, not SGBMSettings"):
        run_mvs(scene["cameras"], scene["images"], None, None, scene["xyz"], scene["point_index"],
                scene["camera_index"], MVSParams(backend="patchmatch-cuda"))


def test_backend_choice_is_checked_before_any_work_and_only_its_settings_reach_the_id(tmp_path):
    import pycolmap
    from tasks.mvs import MVS
    from tasks.params import ParameterError
    kwargs = {"dataset": str(tmp_path), "output_root": str(tmp_path / "out"), "segmenter": "gt"}
    with pytest.raises(ParameterError, match="--mvs-backend 'nope': unknown MVS backend"):
        MVS(**kwargs, mvs_backend="nope")
    if not pycolmap.has_cuda:
        with pytest.raises(ParameterError, match="pycolmap-cuda12.*--mvs-backend sgbm"):
            MVS(**kwargs, mvs_backend="patchmatch-cuda")
    base = MVS(**kwargs)
    assert base.settings().backend == "sgbm"
    same = MVS(**kwargs, mvs_patchmatch_window_radius=7, mvs_patchmatch_iterations=3)
    assert same.config_id() == base.config_id(), "another backend's setting changes nothing"
    assert MVS(**kwargs, mvs_sgbm_block_size=7).config_id() != base.config_id()
    assert MVS(**kwargs, mvs_sgbm_block_size=7).settings().depth.block_size == 7


def test_patchmatch_backend_maps_between_distorted_and_pinhole_pixels(scene):
    """What the GPU backend does on the CPU side: undistort the images for PatchMatch, and sample its
    pinhole depth maps back at every original pixel. A plane's exact depths survive the round trip."""
    from data.cameras import image_rays
    from tasks.mvs.backends import patchmatch_cuda
    cams = scene["cameras"]
    distorted = CameraSet(list(cams.names), cams.K.copy(), np.tile([[-0.08, 0.01, 0, 0, 0]], (len(cams), 1)),
                          cams.cam_from_world.copy(), cams.widths.copy(), cams.heights.copy())
    pinhole = patchmatch_cuda._pinhole(distorted)
    assert not pinhole.is_distorted(0) and distorted.is_distorted(0)
    image = scene["images"][0]
    assert patchmatch_cuda._undistorted(pinhole, 0, image) is image
    assert patchmatch_cuda._undistorted(distorted, 0, image).shape == image.shape

    def plane_depth(cameras):          # a plane tilted about the y axis: z = 10 / (1 + 0.5 x), x = X / Z
        rays = image_rays(cameras, 0, H, W)
        return (10.0 / (1.0 + 0.5 * rays[..., 0])).astype(np.float32)

    back = patchmatch_cuda._back_to_original(distorted, 0, plane_depth(pinhole))
    truth = plane_depth(distorted)
    inside = back > 0
    assert inside.mean() > 0.9
    error = np.abs(back - truth) / truth
    assert np.median(error[inside]) < 1e-3
    unmapped = np.abs(plane_depth(pinhole) - truth) / truth   # what taking the pinhole map as it is would give
    assert np.percentile(error[inside], 95) < 0.2 * np.percentile(unmapped[inside], 95)


def test_a_damaged_depth_map_names_the_folder_to_remove(tmp_path):
    """A depth map file cut short (a disk fault): the error names the file and the folder to remove."""
    from data.io import InputError
    from tasks.mvs import read_depth_map, write_depth_map
    from tasks.mvs.depth import DepthResult
    path = tmp_path / "mvs_block-x" / "depth_maps" / "view_000.npz"
    depth = np.arange(12, dtype=np.float32).reshape(3, 4)
    write_depth_map(path, DepthResult(depth, np.zeros((3, 4, 3), np.float32), partner=np.full((3, 4), -1, np.int16)))
    read = read_depth_map(path)
    np.testing.assert_array_equal(read["depth"], depth)
    assert read["partner"].dtype == np.int16
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match=r"view_000\.npz cannot be read.*remove its folder .*mvs_block-x and run"):
        read_depth_map(path)


def test_a_view_without_a_depth_map_counts_zero_in_the_stage_figures():
    """A registered view with no neighbour or no sparse point gets an empty depth map whose
    statistics lack the agreement figures (the Lund street's 2-view model summed None there)."""
    from tasks.mvs.backends.sgbm import depth_maps
    cameras = CameraSet(["a"], np.array([[[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]]]), np.zeros((1, 5)),
                        np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)[None], np.array([64]), np.array([48]))
    image = np.zeros((48, 64, 3), np.uint8)
    sparse = (np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    [result] = depth_maps(cameras, [image], None, None, sparse, [[]], SGBMSettings())
    figures = view_figures(result.stats)
    assert list(figures) == list(PER_VIEW_STATS) and all(value == 0 for value in figures.values())


def test_a_camera_moving_forward_gets_depth_by_plane_sweep():
    """A street walked forward (walls on both sides, one at the end): no pair can be rectified,
    so the neighbours are the forward ones and their depths come from the plane sweep."""
    rng = np.random.default_rng(3)
    left = Plane((-4, -3, 0), (0, 0, 1), (0, 1, 0), (40, 6), _texture(rng, 1000), CLASS_ID["building"], 0.04)
    right = Plane((4, -3, 0), (0, 0, 1), (0, 1, 0), (40, 6), _texture(rng, 1000), CLASS_ID["building"], 0.04)
    end = Plane((-4, -3, 40), (1, 0, 0), (0, 1, 0), (8, 6), _texture(rng, 400), CLASS_ID["building"], 0.02)
    planes = [left, right, end]
    centres = [(0.0, 0, 0), (0.1, 0, 1.5), (0.0, 0, 3.0)]
    cameras = _cameras(centres, [(c[0], 0, 100) for c in centres])
    images, labels, depths = _render(cameras, planes)
    sparse = _sparse(cameras, depths, rng)
    nb = select_neighbours(cameras, *sparse, ViewSelection(n_neighbours=2))
    assert sorted(nb[1]) == [0, 2]
    res = compute_depth_map(1, nb[1], cameras, images, [None] * 3, labels, SGBMSettings(), sparse=sparse)
    assert all(p["method"] == "plane sweep" for p in res.stats["pair_info"])
    err, ok = _rel_depth_error(res.depth, depths[1])
    walls = depths[1] < 30                                  # the side walls (the end wall is near the epipole)
    assert ok[walls].mean() > 0.3, ok[walls].mean()
    assert np.median(err) < 0.015 and np.mean(err < 0.05) > 0.95, (np.median(err), np.mean(err < 0.05))
