"""The set-up of a benchmark script (``python bench/<name>.py``: bench/ is then on ``sys.path`` already), imported
before anything that loads numpy: the repository importable, and one BLAS thread, as the services run
(services/runtime.py sets the same), since OpenBLAS reads its thread count when numpy loads it."""

from __future__ import annotations

import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for _path in (str(REPO), str(REPO / "bench")):
    if _path not in sys.path:
        sys.path.insert(0, _path)
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
