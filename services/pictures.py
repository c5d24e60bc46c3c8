"""What makes a picture of a cloud or a map readable: a scale bar in metres, the axes (x
east, y north), a colour legend for distance, the stations numbered. Drawn with OpenCV on
BGR uint8 images, in place.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np

Array = np.ndarray[Any, Any]

INK = (40, 40, 40)
FONT = cv2.FONT_HERSHEY_SIMPLEX


def _text(image: Array, text: str, at: tuple[int, int], scale: float = 0.5) -> None:
    cv2.putText(image, text, at, FONT, scale, INK, 1, cv2.LINE_AA)


def nice_length_m(px_per_m: float, target_px: float = 150.0) -> float:
    """1, 2 or 5 times a power of ten metres, near ``target_px`` long on the picture."""
    raw = target_px / max(px_per_m, 1e-9)
    power = 10.0 ** math.floor(math.log10(raw))
    return max((m * power for m in (1.0, 2.0, 5.0) if m * power <= raw), default=power)


def scale_bar(image: Array, px_per_m: float) -> None:
    """A bar of a round number of metres in the bottom-left corner, labelled."""
    height = image.shape[0]
    length_m = nice_length_m(px_per_m)
    length_px = round(length_m * px_per_m)
    x0, y0 = 16, height - 20
    cv2.rectangle(image, (x0, y0 - 5), (x0 + length_px, y0), INK, -1)
    label = f"{length_m:g} m" if length_m >= 1 else f"{length_m * 100:g} cm"
    _text(image, label, (x0, y0 - 10))


def axes(image: Array, *, north_up: bool = True) -> None:
    """x (east) and y (north) arrows in the bottom-right corner."""
    height, width = image.shape[:2]
    ox, oy = width - 70, height - 24
    cv2.arrowedLine(image, (ox, oy), (ox + 40, oy), INK, 2, cv2.LINE_AA, tipLength=0.25)
    _text(image, "x east", (ox - 8, oy + 16), 0.4)
    if north_up:
        cv2.arrowedLine(image, (ox, oy), (ox, oy - 40), INK, 2, cv2.LINE_AA, tipLength=0.25)
        _text(image, "y north", (ox + 4, oy - 44), 0.4)


def colour_legend(image: Array, max_m: float, lut_rgb: Array) -> None:
    """The distance colours (``lut_rgb``: 256 RGB entries, near to far) as a bar along the
    top right, labelled 0 .. ``max_m`` metres."""
    width = image.shape[1]
    bar_w, bar_h = 200, 12
    x0, y0 = width - bar_w - 20, 20
    ramp = lut_rgb[np.linspace(0, 255, bar_w).astype(int)][:, ::-1]  # RGB -> BGR
    image[y0 : y0 + bar_h, x0 : x0 + bar_w] = np.repeat(ramp[None, :, :], bar_h, axis=0)
    cv2.rectangle(image, (x0, y0), (x0 + bar_w - 1, y0 + bar_h), INK, 1)
    _text(image, "0", (x0, y0 + bar_h + 14), 0.4)
    _text(image, f"{max_m:g} m from the station", (x0 + bar_w - 150, y0 + bar_h + 14), 0.4)


def stations(image: Array, pixels: Sequence[tuple[int, int]]) -> None:
    """Each station a ringed, numbered dot."""
    for number, (u, v) in enumerate(pixels, 1):
        cv2.circle(image, (u, v), 7, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.circle(image, (u, v), 7, INK, 2, cv2.LINE_AA)
        _text(image, str(number), (u + 9, v - 6), 0.5)
