"""The compiled sums of one scan-matcher iteration (``_bilinear.c``; see matcher.py)."""

from typing import Any

def sums(
    field: Any, beams: Any, c: float, s: float, shift_u: float, shift_v: float, scale: float, /
) -> tuple[
    float, float, tuple[float, float, float, float, float, float], tuple[float, float, float]
]: ...
def sums_bicubic(
    field: Any, beams: Any, c: float, s: float, shift_u: float, shift_v: float, scale: float, /
) -> tuple[
    float, float, tuple[float, float, float, float, float, float], tuple[float, float, float]
]: ...
