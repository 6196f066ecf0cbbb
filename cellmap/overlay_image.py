"""An image artist for the overlay's blended RGB picture that raster backends draw without float copies.

Matplotlib draws an 8-bit RGB image on a raster canvas by converting it to float RGBA, resampling that to the
output pixels, and converting back to 8 bits: at 300 dpi about 0.3 s of the overlay PNG's 0.6 s of drawing.
Nearest-neighbour resampling only copies pixels, so :class:`NearestRGBImage` resamples the 8-bit RGBA image
itself, with the same output box and transform as :meth:`matplotlib.image._ImageBase._make_image`: the same
pixels (tests compare the two), in half the time. Vector backends (SVG, PDF) embed the image unsampled, as
before; any other case (other interpolation, alpha, non-8-bit data) is matplotlib's own, and so is every case
on matplotlib before 3.11, whose resampling gives other pixels (3.8-3.10: 42 % of the pixels differ).
"""

from __future__ import annotations

import matplotlib
import numpy as np
from matplotlib import image as mimage
from matplotlib.transforms import Affine2D, Bbox, IdentityTransform
from packaging.version import Version   # a dependency of matplotlib


#: The matplotlib versions whose 8-bit resampling this artist reproduces pixel for pixel (tested).
SAME_PIXELS_AS_MATPLOTLIB = Version(matplotlib.__version__).release >= (3, 11)


class NearestRGBImage(mimage.AxesImage):
    """:class:`matplotlib.image.AxesImage` whose raster drawing of 8-bit RGB(A) data, interpolation
    ``"none"`` or ``"nearest"`` and no alpha, resamples the 8-bit data directly."""

    def _make_image(self, A, in_bbox, out_bbox, clip_bbox, magnification=1.0, unsampled=False,
                    round_to_pixel_border=True):
        if (not SAME_PIXELS_AS_MATPLOTLIB or unsampled or not round_to_pixel_border or A.dtype != np.uint8
                or A.ndim != 3 or A.shape[2] not in (3, 4) or self.get_interpolation() not in ("none", "nearest")
                or self.get_alpha() is not None):
            return super()._make_image(A, in_bbox, out_bbox, clip_bbox, magnification, unsampled=unsampled,
                                       round_to_pixel_border=round_to_pixel_border)
        clipped_bbox = Bbox.intersection(out_bbox, clip_bbox)
        if clipped_bbox is None:
            return None, 0, 0, None
        # the output box rounded to whole pixels as matplotlib rounds it
        x0, y0, x1, y1 = clipped_bbox.extents * magnification
        magnified_bbox = Bbox.from_extents([np.floor(x0 + 0.5), np.ceil(y0 - 0.5 - 1e-8),
                                            np.floor(x1 + 0.5 + 1e-8), np.ceil(y1 - 0.5)])
        if magnified_bbox.width == 0 or magnified_bbox.height == 0:
            return None, 0, 0, None
        flip = (Affine2D().translate(0, -A.shape[0]).scale(1, -1) if self.origin == "upper"
                else IdentityTransform())
        to_display = flip + (Affine2D().scale(in_bbox.width / A.shape[1], in_bbox.height / A.shape[0])
                             .translate(in_bbox.x0, in_bbox.y0) + self.get_transform())
        transform = to_display + Affine2D().scale(magnification).translate(-magnified_bbox.x0, -magnified_bbox.y0)
        rgba = A if A.shape[2] == 4 else np.dstack([A, np.full(A.shape[:2], 255, np.uint8)])
        out_shape = (int(magnified_bbox.height), int(magnified_bbox.width))
        output = mimage._resample(self, np.ascontiguousarray(rgba), out_shape, transform)
        return output, magnified_bbox.x0 / magnification, magnified_bbox.y0 / magnification, transform


def show_rgb(ax, rgb: np.ndarray, *, extent) -> NearestRGBImage:
    """``ax.imshow(rgb, extent=extent, origin="upper", interpolation="none")`` as a :class:`NearestRGBImage`
    (the steps of :meth:`matplotlib.axes.Axes.imshow` for RGB data, aspect set by the caller)."""
    image = NearestRGBImage(ax, interpolation="none", origin="upper", extent=extent)
    image.set_data(rgb)
    image.set_clip_path(ax.patch)
    image.set_extent(image.get_extent())
    ax.add_image(image)
    return image
