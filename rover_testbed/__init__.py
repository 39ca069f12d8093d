"""rover-testbed: a MuJoCo physics testbed for planetary-rover SLAM filters."""

import os as _os

# The filters work on matrices of a few hundred rows: multi-threaded BLAS only adds
# contention there (measured 3x slower on 2 busy cores), and campaigns run one process
# per core. Single-threaded by default; set OPENBLAS_NUM_THREADS / OMP_NUM_THREADS to
# override. Takes effect when rover_testbed is imported before numpy (the CLI does).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
