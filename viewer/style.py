"""One colour and name per method, and the look of the reference and truth traces."""

from __future__ import annotations

import colorsys

# distinct on a dark background, in method order (registry order for the defaults)
PALETTE = [
    (255, 127, 14),  # orange
    (44, 160, 44),  # green
    (214, 39, 40),  # red
    (148, 103, 189),  # purple
    (23, 190, 207),  # cyan
    (227, 119, 194),  # pink
    (188, 189, 34),  # olive
    (140, 86, 75),  # brown
]
# visible on the viewer's dark and light themes alike, and unlike any method colour
MEASURED = (31, 119, 180)  # blue
ANALYTIC = (140, 140, 140)  # mid grey, wide: the analytic reference
TRUTH = (240, 200, 0)  # gold, wide
REF_WIDTH = 3.0
EST_WIDTH = 1.5


def method_color(index: int) -> tuple[int, int, int]:
    """Colour of the ``index``-th configured method (golden-ratio hues past the palette)."""
    if index < len(PALETTE):
        return PALETTE[index]
    hue = (index * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.65, 0.95)
    return (round(r * 255), round(g * 255), round(b * 255))
