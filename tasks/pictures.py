"""Drawing helpers that the pictures of several stages share (Evaluate's, Comparison's)."""
from __future__ import annotations

import cv2
import numpy as np

from data.classes import PALETTE

MATCH_PANEL_WIDTH = 640   # each image of a matches picture is drawn this wide
MAX_MATCH_LINES = 250     # lines drawn per panel (a random subset beyond), so that each stays visible


def put_text(canvas, text, org, scale=0.5, colour=(230, 230, 230), thickness=1):
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def side_by_side(panels: list[tuple[np.ndarray, str]], gap: int = 8) -> np.ndarray:
    """RGB pictures of one height placed side by side, each with its caption on a dark band."""
    band = 28
    height = max(p.shape[0] for p, _ in panels) + band
    width = sum(p.shape[1] for p, _ in panels) + gap * (len(panels) - 1)
    canvas = np.full((height, width, 3), 255, np.uint8)
    x = 0
    for picture, caption in panels:
        h, w = picture.shape[:2]
        canvas[:band, x:x + w] = 20
        put_text(canvas, caption, (x + 6, 19), 0.5)
        canvas[band:band + h, x:x + w] = picture
        x += w + gap
    return canvas


def _pair_canvas(image1: np.ndarray, image2: np.ndarray) -> tuple[np.ndarray, float, float, int]:
    """Both images side by side at MATCH_PANEL_WIDTH, dimmed so that lines stand out; the scale of
    each and the x offset of the second."""
    s1, s2 = MATCH_PANEL_WIDTH / image1.shape[1], MATCH_PANEL_WIDTH / image2.shape[1]
    a = cv2.resize(image1, (MATCH_PANEL_WIDTH, round(image1.shape[0] * s1)), interpolation=cv2.INTER_AREA)
    b = cv2.resize(image2, (MATCH_PANEL_WIDTH, round(image2.shape[0] * s2)), interpolation=cv2.INTER_AREA)
    height = max(a.shape[0], b.shape[0])
    canvas = np.zeros((height, 2 * MATCH_PANEL_WIDTH, 3), np.uint8)
    canvas[:a.shape[0], :MATCH_PANEL_WIDTH] = a
    canvas[:b.shape[0], MATCH_PANEL_WIDTH:] = b
    return (canvas * 0.6).astype(np.uint8), s1, s2, MATCH_PANEL_WIDTH


def _draw_lines(canvas, p1, p2, colours, thickness=1):
    for (x1, y1), (x2, y2), colour in zip(p1, p2, colours):
        cv2.line(canvas, (int(round(x1)), int(round(y1))), (int(round(x2)), int(round(y2))),
                 tuple(int(c) for c in colour), thickness, cv2.LINE_AA)


def _some(rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """At most MAX_MATCH_LINES of rows, a random subset in their order."""
    return rows if len(rows) <= MAX_MATCH_LINES else rows[np.sort(rng.choice(len(rows), MAX_MATCH_LINES, replace=False))]


def matches_picture(image1: np.ndarray, image2: np.ndarray, keypoints1: np.ndarray, keypoints2: np.ndarray,
                    unconstrained: np.ndarray, constrained: np.ndarray, labels1: np.ndarray,
                    names: tuple[str, str]) -> np.ndarray:
    """One pair's good matches, as figure 6 of Stathopoulou & Remondino (2019) shows them: on top
    the unconstrained ones (green, and red where the label constraint removes them), below the
    constrained ones in the colour of their class. Matches are (M, 2) keypoint indices."""
    rng = np.random.default_rng(0)
    kept = {tuple(m) for m in constrained.tolist()}
    removed = np.array([tuple(m) not in kept for m in unconstrained.tolist()], bool)

    def panel(caption: str, layers: list[tuple[np.ndarray, np.ndarray, int]]) -> np.ndarray:
        canvas, s1, s2, offset = _pair_canvas(image1, image2)
        for rows, colours, thickness in layers:
            pick = _some(np.arange(len(rows)), rng)
            _draw_lines(canvas, keypoints1[rows[pick, 0], :2] * s1, keypoints2[rows[pick, 1], :2] * s2 + [offset, 0],
                        colours[pick], thickness)
        band = np.full((30, canvas.shape[1], 3), 20, np.uint8)
        put_text(band, f"{names[0]} - {names[1]}   {caption}", (8, 20), 0.5)
        return np.vstack([band, canvas])

    def plain(rows, colour, thickness):
        return rows, np.tile(np.array(colour, np.uint8), (len(rows), 1)), thickness

    top = panel(f"unconstrained: {len(unconstrained)} good matches, {int(removed.sum())} (red) that the labels refuse",
                [plain(unconstrained[~removed], (60, 220, 60), 1), plain(unconstrained[removed], (255, 30, 30), 2)])
    bottom = panel(f"constrained: {len(constrained)} good matches, coloured by class",
                   [(constrained, PALETTE[labels1[constrained[:, 0]]], 1)])
    return np.vstack([top, np.full((8, top.shape[1], 3), 255, np.uint8), bottom])
