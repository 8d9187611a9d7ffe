"""report.html and summary.html as text: one self-contained page each (styles, pictures and the
viewer inlined), written from report.json's figures without computing any of its own.

A figure the report holds as null shows as "n/a" (not computed: no ground truth), never as zero.
"""
from __future__ import annotations

import base64
import html
import json
import urllib.parse
from pathlib import Path

import cv2
import numpy as np

from data.classes import CLASS_NAMES, PALETTE

MISSING = "n/a"
PICTURE_WIDTH = 1280  # pictures are embedded at most this wide
JPEG_QUALITY = 88

STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1200px; padding: 0 16px 48px; color: #222; }
h1 { font-size: 22px; margin: 20px 0 4px; } h2 { font-size: 17px; margin: 28px 0 8px; border-bottom: 1px solid #ddd; }
.sub { color: #666; margin: 0 0 12px; word-break: break-all; }
.cards { display: flex; flex-wrap: wrap; gap: 8px; }
.card { background: #f4f4f6; border-radius: 6px; padding: 8px 12px; min-width: 130px; }
.card b { display: block; font-size: 19px; }
table { border-collapse: collapse; margin: 6px 0; } th, td { padding: 3px 10px; border-bottom: 1px solid #e4e4e4; text-align: right; }
th:first-child, td:first-child { text-align: left; } th { background: #f4f4f6; }
.warn { background: #fff4d6; border-left: 4px solid #e0a800; padding: 6px 10px; margin: 4px 0; }
.bad { color: #b00020; }
.swatch { display: inline-block; width: 11px; height: 11px; border: 1px solid #888; vertical-align: -1px; }
.viewer { display: flex; gap: 12px; height: 560px; }
.viewer-canvas { flex: 1; background: #202020; border-radius: 6px; overflow: hidden; color: #ddd; }
.viewer-controls { width: 230px; display: flex; flex-direction: column; gap: 8px; }
.viewer-controls fieldset { border: 1px solid #ddd; border-radius: 6px; } .class-toggle { display: block; }
figure { display: inline-block; margin: 6px; vertical-align: top; } figure img { max-width: 560px; border-radius: 4px; }
figcaption { color: #555; font-size: 12px; }
td.bars { text-align: left; } .bar { display: inline-block; height: 10px; background: #5b7dd8; vertical-align: middle; }
"""


def fmt(value, digits: int = 3, unit: str = "") -> str:
    """A figure as text: ints with thousands separators, floats to `digits`, None as n/a."""
    if value is None:
        return MISSING
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, np.integer)):
        return f"{int(value):,}{unit}"
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.{digits}f}{unit}"
    return html.escape(str(value))


def share(value) -> str:
    """A share in [0, 1] as a percentage, None as n/a."""
    return fmt(None if value is None else 100 * value, 1, " %")


def table(header: list[str], rows: list[list]) -> str:
    """An HTML table; cells are pre-formatted HTML (use `fmt`)."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def picture_uri(path: Path) -> str:
    """A picture as a data: URI, at most PICTURE_WIDTH wide: JPEG for photos and renders (a tenth
    of the PNG's bytes), PNG for charts (sharp lines and text)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise OSError(f"cannot read the picture {path}")
    if image.shape[1] > PICTURE_WIDTH:
        scale = PICTURE_WIDTH / image.shape[1]
        image = cv2.resize(image, (PICTURE_WIDTH, round(image.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    chart = path.stem.startswith(("confusion", "chart"))
    ok, data = cv2.imencode(".png" if chart else ".jpg", image, [] if chart else [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise OSError(f"cannot encode the picture {path}")
    return f"data:image/{'png' if chart else 'jpeg'};base64,{base64.b64encode(data.tobytes()).decode('ascii')}"


def link(relative_path: str) -> str:
    """An href for a relative file path: URL-quoted (a '#' or '%' in a folder name stays a name)
    and starting with './' (a folder called 'javascript:x' stays a folder)."""
    return html.escape("./" + urllib.parse.quote(relative_path))


def class_cell(name: str) -> str:
    colour = PALETTE[CLASS_NAMES.index(name)] if name in CLASS_NAMES else (255, 255, 255)
    return f'<span class="swatch" style="background:rgb({",".join(map(str, colour))})"></span> {html.escape(name)}'


def key_figures(report: dict) -> str:
    sfm, mvs = report.get("sfm") or {}, report.get("mvs") or {}
    dense = (report.get("label_transfer") or {}).get("dense") or {}
    seg = report.get("segmentation") or {}
    timings = report.get("timings_s") or {}
    cards = [
        ("registered", f"{fmt(sfm.get('registered'))} / {fmt(sfm.get('images'))}"),
        ("sparse points", fmt(sfm.get("points3d"))),
        ("dense points", fmt(mvs.get("dense_points"))),
        ("dense F-score", fmt(mvs.get("fscore"))),
        ("dense label accuracy", fmt(dense.get("accuracy"))),
        ("segmentation F1", fmt(seg.get("f1"))),
        ("time", fmt(sum(timings.values()) if timings else None, 0, " s")),
    ]
    return '<div class="cards">' + "".join(f'<div class="card">{html.escape(k)}<b>{v}</b></div>' for k, v in cards) + "</div>"


def segmentation_section(seg: dict) -> str:
    if not seg or seg.get("per_class") is None:
        return "<p>No ground-truth label maps (labels/): segmentation is not scored.</p>"
    overall = table(["pixel accuracy", "precision", "recall", "F1 (macro)"],
                    [[fmt(seg.get(k)) for k in ("accuracy", "precision", "recall", "f1")]])
    rows = [[class_cell(name)] + [fmt(scores.get(k)) for k in ("precision", "recall", "f1", "iou")]
            for name, scores in seg["per_class"].items()]
    return overall + table(["class", "precision", "recall", "F1", "IoU"], rows)


def matching_section(matching: dict) -> str:
    rows = [[kind, fmt(matching.get(f"good_matches_{kind}")), fmt(matching.get(f"inliers_{kind}")),
             fmt(matching.get(f"inlier_ratio_{kind}")), fmt(matching.get(f"inlier_ratio_same_model_{kind}"))]
            for kind in ("unconstrained", "constrained")]
    located = f" ({matching['located_images']} photos by position)" if matching.get("pairing") == "spatial" else ""
    pairing = (f"<p>Pairing {fmt(matching.get('pairing'))}{located}: {fmt(matching.get('pairs'))} pairs matched "
               f"({fmt(matching.get('matcher'))} matcher), then {fmt(matching.get('pairs_added_by_sfm'))} more by SfM "
               f"after its first mapping: {share(matching.get('pairs_matched_share'))} of all pairs")
    if matching.get("pairs_overlapping") is not None:
        pairing += (f"; of the {fmt(matching['pairs_overlapping'])} pairs that truly overlap, "
                    f"{share(matching.get('overlapping_pairs_kept'))} matched "
                    f"({share(matching.get('overlapping_pairs_kept_by_pairing'))} by the pairing); of each image's "
                    f"{fmt(matching.get('closest_partners_count'))} most overlapping partners, {share(matching.get('closest_partners_kept'))}")
    note = pairing + (f".</p><p>Constrained matching changes the good matches by "
                      f"{fmt(matching.get('good_matches_change_pct'), 1, ' %')}; "
                      f"{fmt(matching.get('pairs_model_changed'))} pairs got another two-view model.</p>")
    return note + table(["matches", "good (ratio test)", "verified inliers", "inlier ratio",
                         "inlier ratio, same model"], rows)


def sfm_section(sfm: dict) -> str:
    left_out = sfm.get("left_out") or {}
    rows = [["images registered", f"{fmt(sfm.get('registered'))} of {fmt(sfm.get('images'))}"],
            ["mapper", fmt(sfm.get("mapper"))],
            ["photos left out of the model", fmt("; ".join(f"{name}: {why}" for name, why in left_out.items()) or "none")],
            ["sparse points", fmt(sfm.get("points3d"))],
            ["pairs added after the first mapping (images it left out, pairs it shows overlapping)",
             fmt(sfm.get("pairs_added"))],
            ["mean reprojection error (px)", fmt(sfm.get("mean_reprojection_error"))],
            ["rotation error, median (deg)", fmt(sfm.get("rotation_error_deg_median"))],
            ["position error, median", fmt(sfm.get("position_error_median"), 4)]]
    return table(["structure from motion", ""], rows)


def georef_section(georef: dict) -> str:
    """How the survey was put in its CRS, the residuals per point, and a plan of the cameras, the
    GPS fixes and the ground control points in CRS coordinates."""
    if not georef or georef.get("method") in (None, "none"):
        return ("<p>Not georeferenced: the photos carry no GPS and the dataset has no <code>gcp_list.txt</code> "
                "or <code>geo.txt</code>; the model is in SfM's own frame and scale.</p>")
    residuals = georef.get("residuals") or {}
    offset = georef.get("offset") or []
    rows = [["method", fmt(georef.get("method"))], ["CRS", fmt(georef.get("crs"))],
            ["local frame = CRS minus", fmt(" ".join(f"{v:.0f}" for v in offset))],
            ["positions from", fmt(georef.get("gps_source"))],
            ["scale (m per SfM unit)", fmt(georef.get("scale"), 4)],
            ["GPS residual, horizontal median (m)", fmt(residuals.get("gps_horizontal_median_m"), 2)],
            ["GPS residual, vertical median (m)", fmt(residuals.get("gps_vertical_median_m"), 2)],
            ["control points RMSE (m)", fmt(residuals.get("gcp_rmse_m"), 4)],
            ["check points RMSE (m)", fmt(residuals.get("checkpoint_rmse_m"), 4)]]
    out = table(["georeferencing", ""], rows)
    control = [p for p in residuals.get("points") or [] if p.get("kind") != "gps"]
    if control:
        out += table(["point", "kind", "marks", "error east, north, up (m)"],
                     [[html.escape(p["name"]), p["kind"], fmt(p.get("marks")),
                       fmt(None if p.get("error_m") is None else " ".join(f"{e:+.3f}" for e in p["error_m"]))]
                      for p in control])
    return out + site_plan(georef)


def site_plan(georef: dict, size: int = 520) -> str:
    """An SVG plan (east right, north up) of the cameras, their GPS fixes and the control points."""
    cameras = list((georef.get("cameras") or {}).values())
    points = (georef.get("residuals") or {}).get("points") or []
    everything = cameras + [p["position"] for p in points if p.get("position")]
    if not everything:
        return ""
    xy = np.asarray(everything, float)[:, :2]
    low, high = xy.min(0), xy.max(0)
    span = max(float((high - low).max()), 1.0)
    pad = 40

    def at(p):
        return (pad + (p[0] - low[0]) / span * (size - 2 * pad), size - pad - (p[1] - low[1]) / span * (size - 2 * pad))
    marks = [f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="#2563eb"/>' for x, y in map(at, cameras)]
    for p in points:
        if not p.get("position"):
            continue
        x, y = at(p["position"])
        if p["kind"] == "gps":
            marks.append(f'<path d="M{x - 3:.1f},{y - 3:.1f}L{x + 3:.1f},{y + 3:.1f}M{x - 3:.1f},{y + 3:.1f}'
                         f'L{x + 3:.1f},{y - 3:.1f}" stroke="#888" stroke-width="1.2"/>')
        else:
            colour = "#dc2626" if p["kind"] == "gcp" else "#f59e0b"
            marks.append(f'<path d="M{x:.1f},{y - 6:.1f}L{x + 5:.1f},{y + 4:.1f}L{x - 5:.1f},{y + 4:.1f}Z" '
                         f'fill="{colour}"><title>{html.escape(p["name"])}</title></path>')
    crs = html.escape(str(georef.get("crs")))
    labels = (f'<text x="{pad}" y="{size - 12}" font-size="11">E {low[0]:.1f}</text>'
              f'<text x="{size - pad}" y="{size - 12}" font-size="11" text-anchor="end">E {low[0] + span:.1f}</text>'
              f'<text x="4" y="{size - pad}" font-size="11">N {low[1]:.1f}</text>'
              f'<text x="4" y="{pad - 8}" font-size="11">N {low[1] + span:.1f}</text>'
              f'<text x="{size / 2}" y="14" font-size="12" text-anchor="middle">{crs}: cameras (blue), GPS fixes '
              '(grey), control points (red), check points (amber)</text>')
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{size}" height="{size}" '
            f'style="border:1px solid #ddd;background:#fff">{labels}{"".join(marks)}</svg>')


def mvs_section(mvs: dict) -> str:
    rows = [["dense points", fmt(mvs.get("dense_points"))],
            ["removed by mask", fmt(mvs.get("removed_by_mask_pct"), 2, " %")],
            ["rejected by label", fmt(mvs.get("rejected_by_label"))],
            ["points outside the scene box", fmt(mvs.get("outside_scene_box_pct"), 2, " %")]]
    out = table(["dense cloud", ""], rows)
    if mvs.get("at_tau"):
        out += table(["tau", "", "accuracy", "completeness", "F-score"],
                     [[fmt(s["tau"], 3), fmt(s.get("basis")), fmt(s["accuracy"]), fmt(s["completeness"]),
                       fmt(s["fscore"])] for s in mvs["at_tau"]])
        if mvs.get("per_class"):
            out += table(["class (at tau = 1 % of the object)", "truth points", "completeness", "points",
                          "accuracy"],
                         [[class_cell(name), fmt(s["truth_points"]), fmt(s["completeness"]), fmt(s["points"]),
                           fmt(s["accuracy"])] for name, s in mvs["per_class"].items()])
    else:
        out += "<p>No ground-truth surface (gt/points.ply): accuracy and completeness are not scored.</p>"
    return out


def transfer_section(transfer: dict) -> str:
    clouds = {kind: block for kind, block in transfer.items() if kind != "dense_views" and block}
    rows = [[kind] + [fmt(block.get(k), 2 if k.endswith("pct") else 3) for k in
                      ("points", "labeled_pct", "ambiguous_pct", "accuracy", "border_accuracy")]
            for kind, block in clouds.items()]
    out = table(["cloud", "points", "labelled %", "ambiguous %", "label accuracy", "at class borders"], rows)
    scored = {kind: block["per_class"] for kind, block in clouds.items() if block.get("per_class")}
    if scored:
        names = list(next(iter(scored.values())))
        out += table(["class (F1)"] + list(scored), [[class_cell(name)] + [fmt((per.get(name) or {}).get("f1"))
                                                                       for per in scored.values()] for name in names])
    views = transfer.get("dense_views")
    if views:
        out += (f"<p>What the label maps allow: of the {fmt(views['points'])} scored dense points that views see "
                f"labelled, no view labels {fmt(views['no_view_right_pct'], 1, ' %')} right, so a labelling that "
                f"takes one of a point's views' labels is right on at most {share(views['accuracy_ceiling'])} of "
                f"them; most views are wrong on {fmt(views['most_views_wrong_pct'], 1, ' %')}.</p>")
        out += table(["true class", "no view right"], [[class_cell(name), fmt(per.get("no_view_right_pct"), 1, " %")]
                                                       for name, per in (views.get("per_class") or {}).items()])
    return out


def geometry_section(geometry: dict) -> str:
    """LabelGeometry's walls, its openings' depths, what it changed and the recess of the final
    window and door points (report.json `geometry`)."""
    if not geometry.get("walls"):
        return ("<p>No wall was found in the dense cloud (or geometry was off, <code>--label-geometry false</code>): "
                "the labels are the diffused ones.</p>")
    unit = "m" if geometry.get("unit") == "m" else "point spacings"
    out = (f"<p>{geometry['walls']} walls (vertical planes, mostly building), lengths in {unit}; the pictures "
           "<code>render_wall_offsets</code> (blue in front of the wall, red behind it) and <code>render_walls</code> "
           "show them.</p>")
    out += table(["wall", "inlier points", "building share", "width", "height", "spread"],
                 [[str(k), fmt(w["inliers"]), fmt(w["building_share"]), fmt(w["width"], 1), fmt(w["height"], 1),
                   fmt(w["sigma"], 2)] for k, w in enumerate(geometry.get("walls_found") or [])])
    depths = geometry.get("opening_depths") or {}
    if depths:
        out += table(["openings", "depth from", "to"], [[html.escape(name), fmt(low, 2), fmt(high, 2)]
                                                          for name, (low, high) in depths.items()])
    changed = geometry.get("changed") or {}
    out += table(["correction", "points relabelled"], [[html.escape(name.replace("_", " ")), fmt(count)]
                                                       for name, count in changed.items()])
    recess = geometry.get("recess") or {}
    out += table(["final class", "points on a wall", "behind the wall: p10", "median", "p90"],
                 [[class_cell(name), fmt(r["points"]), fmt(r["offset_p10"], 2), fmt(r["offset_median"], 2),
                   fmt(r["offset_p90"], 2)] for name, r in recess.items()])
    return out


def timings_section(timings: dict) -> str:
    longest = max(timings.values(), default=0) or 1
    rows = [[html.escape(stage), fmt(seconds, 1), f'<span class="bar" style="width:{int(240 * seconds / longest)}px"></span>']
            for stage, seconds in timings.items()]
    return table(["stage", "seconds", ""], rows).replace("<td><span", '<td class="bars"><span')


def comparison_section(comparison: dict, rows: tuple, pictures: dict[str, str]) -> str:
    """The semantic runs against their no-semantics baselines (CompareSemantics' comparison.json;
    `rows`: the comparison's (label, key, format) rows)."""
    runs = comparison["runs"]
    header = ["metric"] + [f"{r['feature_type']} {'semantic' if r['semantic'] else 'baseline'}" for r in runs]
    body = []
    for label, key, _ in rows:
        cells = [f"{fmt(r['registered'])} / {fmt(r['images'])}" if key == "registered_of" else
                 fmt(r.get(key), 4 if "error" in key else 3) for r in runs]
        body.append([html.escape(label)] + cells)
    return (f"<p>Each feature type run with the labels and without them (the baseline: no label constraint in "
            f"matching, no masks); near a sky border means within {fmt(comparison['sky_border_px'], 1)} px of the "
            "sky's edge in a view that sees the point.</p>" + table(header, body) + pictures_section(pictures))


def pictures_section(pictures: dict[str, str]) -> str:
    return "".join(f'<figure><img src="{uri}" alt="{html.escape(name)}"><figcaption>{html.escape(name)}'
                   "</figcaption></figure>" for name, uri in pictures.items())


def viewer_section(viewer: tuple[dict, str, str] | None, viewer_script: str | None) -> str:
    """The viewer: its metadata, the points block and the mesh block (`viewer_data`), its script."""
    if viewer is None or viewer_script is None:
        return ("<p>The 3D viewer is not built (it needs npm at set-up: run <code>make setup</code>); "
                "the labelled cloud is in the artefacts below.</p>")
    meta, points, mesh = viewer
    shown = (f"{fmt(meta['count'])} of {fmt(meta['total_points'])} points"
             if meta["count"] < meta["total_points"] else f"{fmt(meta['count'])} points")
    faces = f"the mesh at {fmt(meta['mesh']['faces'])} of its {fmt(meta['mesh']['total_faces'])} faces"
    return (f"<p>{shown}, {faces}, {len(meta['cameras'])} cameras. Drag to orbit, right-drag to pan, "
            "wheel to zoom.</p>"
            '<div class="viewer"><div class="viewer-canvas"></div><div class="viewer-controls"></div></div>'
            f'<script type="application/json" id="viewer-meta">{_json_script(meta)}</script>'
            f'<script type="application/octet-stream" id="viewer-points">{points}</script>'
            f'<script type="application/octet-stream" id="viewer-mesh">{mesh}</script>'
            f"<script>{_inline_script(viewer_script)}</script>")


def _inline_script(script: str) -> str:
    """A script safe inside <script>: a '</script' in one of its strings would end the element."""
    return script.replace("</script", "<\\/script")


def _json_script(value) -> str:
    """JSON safe inside <script>: no '<' at all, so neither '</script' nor '<!--' can end or
    change the element."""
    return json.dumps(value).replace("<", "\\u003c")


def report_page(report: dict, pictures: dict[str, str], viewer: tuple[dict, str, str] | None,
                viewer_script: str | None, comparison: str | None = None) -> str:
    """The whole report.html: figures from report.json, pictures as data URIs, the viewer, and the
    comparison with the baseline (`comparison_section`'s HTML) where it was run."""
    title = f"{report.get('dataset', '')}: semantic photogrammetry report"
    warnings = "".join(f'<div class="warn">{html.escape(w)}</div>' for w in report.get("warnings") or [])
    artefacts = table(["artefact", "path (relative to report.json)"],
                      [[html.escape(k), f'<a href="{link(v)}"><code>{html.escape(v)}</code></a>']
                       for k, v in (report.get("artefacts") or {}).items()])
    sections = [
        ("3D model", viewer_section(viewer, viewer_script)),
        ("Segmentation", segmentation_section(report.get("segmentation") or {})),
        ("Matching: constrained against unconstrained", matching_section(report.get("matching") or {})),
        ("Structure from motion", sfm_section(report.get("sfm") or {})),
        ("Georeferencing", georef_section(report.get("georef") or {})),
        ("Dense cloud", mvs_section(report.get("mvs") or {})),
        ("Label transfer", transfer_section(report.get("label_transfer") or {})),
        ("Geometry that corrects labels", geometry_section(report.get("geometry") or {})),
        ("Timings", timings_section(report.get("timings_s") or {})),
        ("Pictures", pictures_section(pictures)),
        *([("Semantics against the no-semantics baseline", comparison)] if comparison else []),
        ("Artefacts", artefacts),
    ]
    body = "".join(f"<h2>{html.escape(name)}</h2>{content}" for name, content in sections)
    subtitle = (f"segmenter {fmt(report.get('segmenter'))} · semantic {fmt(report.get('semantic'))} · "
                f"run {fmt(report.get('config_id'))}")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f'<meta name="viewport" content="width=device-width"><style>{STYLE}</style></head><body>'
            f'<h1>{html.escape(title)}</h1><p class="sub">{subtitle}</p>{key_figures(report)}{warnings}{body}'
            "</body></html>")


def summary_page(rows: list[dict], reports: dict[str, dict]) -> str:
    """summary.html: one row per dataset, its status, error, key figures and report link;
    `reports` holds the published report.json of each dataset that finished."""
    header = ["dataset", "status", "registered", "dense points", "dense F-score", "label accuracy",
              "seconds", "error"]
    body = []
    for row in rows:
        report = reports.get(row["name"]) or {}
        sfm, mvs = report.get("sfm") or {}, report.get("mvs") or {}
        dense = (report.get("label_transfer") or {}).get("dense") or {}
        name = html.escape(row["name"])
        if row.get("report_html"):
            name = f'<a href="{link(row["report_html"])}">{name}</a>'
        status = row["status"] if row["status"] == "ok" else f'<span class="bad">{html.escape(row["status"])}</span>'
        registered = f"{fmt(sfm.get('registered'))} / {fmt(sfm.get('images'))}" if sfm else MISSING
        seconds = sum((report.get("timings_s") or {}).values()) if report else None
        error = f"<code>{html.escape(row['error'])}</code>" if row.get("error") else ""
        body.append([name, status, registered, fmt(mvs.get("dense_points")), fmt(mvs.get("fscore")),
                     fmt(dense.get("accuracy")), fmt(seconds, 0), error])
    failed = sum(row["status"] != "ok" for row in rows)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>Batch summary</title>'
            f'<style>{STYLE} td:last-child {{ text-align: left; max-width: 520px; white-space: pre-wrap; }}</style>'
            f"</head><body><h1>Batch summary</h1><p class=\"sub\">{len(rows)} datasets, {failed} failed</p>"
            f"{table(header, body)}</body></html>")
