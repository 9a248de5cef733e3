"""Imported first by the speed benchmarks: every numeric library (and the
cylindtrack binary and worker processes, which inherit the environment) on
one thread, so that each tracker is timed on one core. It must run before
numpy, scipy or cv2 is imported, which is why it is a module of its own."""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
           "VECLIB_MAXIMUM_THREADS", "BLIS_NUM_THREADS", "RAYON_NUM_THREADS", "POLARS_MAX_THREADS"):
    os.environ[_v] = "1"
os.environ.setdefault("OPENCV_FOR_THREADS_NUM", "1")
