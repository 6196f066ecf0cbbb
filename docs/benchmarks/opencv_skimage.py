"""OpenCV or scikit-image, per image job that both libraries can do (issue 14): time and agreement.

The jobs are those cellmap's segmentation runs on every image: a Gaussian blur (float32), a binary opening
with a disc, the labelling of a binary mask (8-connected). Each is run on a real image (BBBC039 A02_s1 by
default) by both libraries, ``--repeats`` times, alternating; the median wall time and how far the outputs
differ are written to ``opencv_skimage.csv`` and ``opencv_skimage.png`` next to this file.

    python docs/benchmarks/opencv_skimage.py [IMAGE.tif] [--repeats 15]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import tifffile
from skimage import filters, measure, morphology

HERE = Path(__file__).resolve().parent
DEFAULT_IMAGE = HERE.parents[2] / "shared" / "data" / "bbbc039" / "images" / "A02_s1.tif"
SIGMA_PX = 3.0
DISC_RADIUS_PX = 3


def _disc(radius_px: int) -> np.ndarray:
    return morphology.disk(radius_px).astype(np.uint8)


def jobs(image: np.ndarray) -> dict[str, dict]:
    """Per job: the OpenCV and the scikit-image call on the same input, and how their outputs compare."""
    plane = image.astype(np.float32)
    plane = (plane - plane.min()) / max(float(np.ptp(plane)), 1e-12)
    mask = cv2.GaussianBlur(plane, (0, 0), SIGMA_PX) > filters.threshold_otsu(plane)
    mask_u8 = mask.astype(np.uint8)
    disc = _disc(DISC_RADIUS_PX)  # the same footprint for both

    def same_partition(a, b) -> str:
        na, nb = int(a.max()), int(b.max())
        pairs = np.unique(np.stack([a.ravel(), b.ravel()]), axis=1)  # one-to-one labels <=> as many pairs
        return f"{na} vs {nb} components, same partition: {pairs.shape[1] == na + 1 == nb + 1}"

    return {
        "gaussian blur (float32, sigma 3 px)": {
            "opencv": lambda: cv2.GaussianBlur(plane, (0, 0), SIGMA_PX, borderType=cv2.BORDER_REFLECT),
            "scikit-image": lambda: filters.gaussian(plane, sigma=SIGMA_PX, mode="mirror", truncate=4.0,
                                                     preserve_range=True),
            "compare": lambda a, b: f"max |difference| {float(np.max(np.abs(a - b))):.2g} (image range 1)",
        },
        "binary opening (disc r 3 px)": {
            "opencv": lambda: cv2.morphologyEx(mask_u8, cv2.MORPH_OPEN, disc).astype(bool),
            "scikit-image": lambda: morphology.opening(mask, disc.astype(bool)),
            "compare": lambda a, b: f"{int(np.count_nonzero(a != b))} of {a.size} pixels differ",
        },
        "labelling a binary mask (8-connected)": {
            "opencv": lambda: cv2.connectedComponents(mask_u8, connectivity=8)[1],
            "scikit-image": lambda: measure.label(mask, connectivity=2),
            "compare": same_partition,
        },
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("image", nargs="?", default=str(DEFAULT_IMAGE))
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args(argv)
    image = tifffile.imread(args.image)
    rows = []
    for job, calls in jobs(image).items():
        times = {"opencv": [], "scikit-image": []}
        outputs = {}
        for _ in range(args.repeats):  # alternating, so that a change of machine load hits both
            for lib in times:
                start = time.perf_counter()
                outputs[lib] = calls[lib]()
                times[lib].append(time.perf_counter() - start)
        cv_ms, sk_ms = (1e3 * statistics.median(times[lib]) for lib in times)
        rows.append({"job": job, "opencv_ms": round(cv_ms, 3), "skimage_ms": round(sk_ms, 3),
                     "skimage_over_opencv": round(sk_ms / cv_ms, 2),
                     "agreement": calls["compare"](outputs["opencv"], outputs["scikit-image"]),
                     "image": Path(args.image).name, "shape": "x".join(map(str, image.shape)),
                     "repeats": args.repeats, "opencv": cv2.__version__,
                     "scikit_image": __import__("skimage").__version__, "cv2_threads": cv2.getNumThreads()})
        print(f"{job}: OpenCV {cv_ms:.2f} ms, scikit-image {sk_ms:.2f} ms ({sk_ms / cv_ms:.1f}x); "
              f"{rows[-1]['agreement']}")
    with open(HERE / "opencv_skimage.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 2.8), layout="constrained")
    y = np.arange(len(rows))
    ax.barh(y - 0.2, [r["opencv_ms"] for r in rows], 0.4, label=f"OpenCV {cv2.__version__}")
    ax.barh(y + 0.2, [r["skimage_ms"] for r in rows], 0.4, label=f"scikit-image {rows[0]['scikit_image']}")
    ax.set_yticks(y, [r["job"] for r in rows])
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel(f"median wall time (ms) of {args.repeats} runs, {rows[0]['image']} {rows[0]['shape']}")
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(HERE / "opencv_skimage.png", dpi=150)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
