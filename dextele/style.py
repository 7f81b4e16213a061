"""One colour convention for every view of a person or a robot: plots, rendered videos, the browser viewer.

Left is blue and right is red everywhere (matplotlib's ``tab:blue`` / ``tab:red``), so a side reads the same
in `motion plot`, `render` and `view`.
"""

from __future__ import annotations

SIDE_RGBA: dict[str, tuple[float, float, float, float]] = {
    "left": (0.122, 0.467, 0.706, 1.0),   # tab:blue
    "right": (0.839, 0.153, 0.157, 1.0),  # tab:red
}
"""RGBA in [0, 1] of each side's arm and hand."""


def side_hex(side: str) -> str:
    """The side's colour as ``#rrggbb`` (for matplotlib, HTML and viser)."""
    r, g, b, _ = SIDE_RGBA[side]
    return "#{:02x}{:02x}{:02x}".format(round(r * 255), round(g * 255), round(b * 255))
