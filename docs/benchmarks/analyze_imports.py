"""Session 12: the imports on the path of a warm ``cellmap analyze`` (K12_s7), each timed in one fresh process.

One CSV line per run (seconds): numpy; pandas (with pyarrow); cv2; scipy's array-API layer (``scipy._lib._util``,
which clones numpy's namespace and so imports numpy.f2py and numpy.testing); the rest of scipy.ndimage (its
functions' docstrings are parsed at import); scikit-image's threshold and watershed with scipy.sparse.csgraph;
scipy.spatial afterwards; cellmap's pipeline and reading the image; ``find_cells`` (segmentation and
measurement, everything imported). Run from the project root, the other jobs paused:

    echo numpy,pandas,cv2,scipy_lib_array_api,ndimage_rest,skimage_sparse,spatial,cellmap_read,find_cells \
        > docs/benchmarks/analyze_imports_session12.csv
    for i in 1 2 3 4 5 6 7; do .venv/bin/python docs/benchmarks/analyze_imports.py \
        >> docs/benchmarks/analyze_imports_session12.csv; done
"""
import time
from pathlib import Path
t0=time.perf_counter()
import numpy as np
t1=time.perf_counter()
import pandas as pd
t2=time.perf_counter()
import cv2
t3=time.perf_counter()
import scipy._lib._util
t4=time.perf_counter()
from scipy import ndimage
t5=time.perf_counter()
from scipy.sparse.csgraph import connected_components
from skimage.filters import threshold_otsu
from skimage.segmentation import watershed
t6=time.perf_counter()
from scipy.spatial import cKDTree
t7=time.perf_counter()
from cellmap import pipeline as P
from cellmap.imageio import read_image
img = read_image(str(Path(__file__).resolve().parents[3] / "shared" / "data" / "bbbc039" / "images" / "K12_s7.tif"))
t8=time.perf_counter()
cells = P.find_cells(img, method="nuclei", name="K12")
t9=time.perf_counter()
print(f"{t1-t0:.3f},{t2-t1:.3f},{t3-t2:.3f},{t4-t3:.3f},{t5-t4:.3f},{t6-t5:.3f},{t7-t6:.3f},{t8-t7:.3f},{t9-t8:.3f}")
