"""Defaults of the figures (config key `viz`)."""

from __future__ import annotations

import ml_collections


def get_section() -> ml_collections.ConfigDict:
    """Sizes and views of `nsjax.viz` figures."""
    c = ml_collections.ConfigDict()
    c.dpi = 100  # dots per inch of saved PNGs: figsize (in) * dpi = pixels
    c.explanation_size = (18.0, 9.0)  # in, (width, height) of the explanation figure: 1800 x 900 px at 100 dpi
    c.bev_forward = (-12.0, 48.0)  # m, x range shown (behind, ahead): 3 s at 16 m/s fits
    c.bev_lateral = 25.0  # m, |y| shown either side
    c.future_box_step = -1  # future GT boxes drawn at this step (index into T; -1 last, None for none)
    c.text_wrap = 78  # characters per line of the reasoning chain
    c.text_lines = 64  # lines of the reasoning chain shown; the rest are counted, not drawn
    return c
