"""A contact sheet of a synthetic collection, for a person to look at."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import bird as B

# one colour per CUB keypoint (BGR for OpenCV drawing)
_KP_COLOURS = [
    (60, 180, 75), (25, 225, 255), (200, 130, 0), (48, 130, 245), (180, 30, 145), (240, 240, 70),
    (230, 50, 240), (60, 245, 210), (190, 190, 250), (128, 128, 0), (255, 190, 230), (40, 110, 170),
    (200, 250, 255), (0, 0, 128), (195, 255, 170),
]


def contact_sheet(out: str | Path, records: list[dict], tile: int = 256, cols: int = 4,
                  names: tuple[str, ...] = B.KEYPOINTS):
    """A PIL image: each record's image with its mask outline, bbox and visible keypoints,
    and a legend of the keypoint ``names`` (the CUB ones by default).

    ``records`` hold ``rel_path``, ``parts`` (3 x K, 1-indexed), ``mask_bits`` (packed
    H*W bits), ``width`` and ``height``.
    """
    import cv2
    from PIL import Image

    n = max(1, len(records))
    rows = (n + cols - 1) // cols
    sheet = np.full((rows * tile, cols * tile, 3), 40, np.uint8)
    for k, r in enumerate(records):
        img = cv2.imread(str(Path(out) / "images" / r["rel_path"]), cv2.IMREAD_COLOR)
        if img is None:
            continue
        h, w = r["height"], r["width"]
        mask = np.unpackbits(r["mask_bits"], count=h * w).reshape(h, w)
        s = (tile - 4) / max(h, w)
        th, tw = max(1, int(round(h * s))), max(1, int(round(w * s)))
        small = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA)
        m = cv2.resize(mask * 255, (tw, th), interpolation=cv2.INTER_LINEAR) > 127
        cnts, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(small, cnts, -1, (0, 255, 0), 1, cv2.LINE_AA)
        parts = np.asarray(r["parts"])
        for j in range(parts.shape[1]):
            if parts[2, j] > 0:
                c = (int(round((parts[0, j] - 1) * s)), int(round((parts[1, j] - 1) * s)))
                col = _KP_COLOURS[j % len(_KP_COLOURS)]
                cv2.circle(small, c, 3, (0, 0, 0), -1, cv2.LINE_AA)
                cv2.circle(small, c, 2, col, -1, cv2.LINE_AA)
        y, x = (k // cols) * tile + (tile - th) // 2, (k % cols) * tile + (tile - tw) // 2
        sheet[y:y + th, x:x + tw] = small
        cv2.putText(sheet, r["rel_path"], ((k % cols) * tile + 4, (k // cols) * tile + 12),
                    cv2.FONT_HERSHEY_PLAIN, 0.8, (255, 255, 255), 1, cv2.LINE_AA)
    # legend (wrapped onto more rows when the names do not fit on one)
    x = 4
    rows: list[list] = [[]]
    for j, name in enumerate(names):
        if x + 12 + 8 * len(name) > sheet.shape[1] and rows[-1]:
            rows.append([])
            x = 4
        rows[-1].append((j, name, x))
        x += 12 + 8 * len(name)
    legend = np.full((22 * len(rows), sheet.shape[1], 3), 40, np.uint8)
    for r_, row in enumerate(rows):
        for j, name, x in row:
            y = 22 * r_
            cv2.circle(legend, (x + 3, y + 11), 3, _KP_COLOURS[j % len(_KP_COLOURS)], -1, cv2.LINE_AA)
            cv2.putText(legend, name, (x + 9, y + 15), cv2.FONT_HERSHEY_PLAIN, 0.8, (230, 230, 230), 1, cv2.LINE_AA)
    sheet = np.concatenate([sheet, legend], axis=0)
    return Image.fromarray(sheet[..., ::-1].copy())
