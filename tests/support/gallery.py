"""Reading the cells of an `autosynth.viz.gallery` PNG back (shared by the gallery tests)."""

from __future__ import annotations


def gallery_cells(png, n: int, titled: bool = True) -> list:
    """The RGB pixels of each of the ``n`` cells of a `autosynth.viz.gallery` PNG and of
    the empty cells after them: the grid is ceil(sqrt(n)) columns wide, below the title
    (the top 8% of the figure when titled), cells of equal size."""
    import math

    import matplotlib.image

    img = matplotlib.image.imread(png)[..., :3]
    assert img.shape[0] > 50 and img.shape[1] > 50, img.shape
    ncols = max(1, math.ceil(math.sqrt(n)))
    nrows = math.ceil(n / ncols)
    h, w = img.shape[:2]
    top = int(round(0.08 * h)) if titled else 0
    ch, cw = (h - top) / nrows, w / ncols
    return [img[top + int(r * ch): top + int((r + 1) * ch), int(c * cw): int((c + 1) * cw)]
            for r in range(nrows) for c in range(ncols)]
