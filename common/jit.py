"""The one switch for compiled kernels: ``jit`` compiles with numba (cached on disk, GIL released) when numba is
installed, and is the identity otherwise, so a kernel's maths is one text either way. ``COMPILED`` says which;
a caller whose loop needs the speed falls back to its readable reference formulation when it is False.

The disk cache is kept per version of the kernels' sources. numba checks a cached kernel only against its own
file, yet compiles the kernels it calls from other files into it: after an edit of ``controller/kernel.py`` alone,
``step_kernel.control_step`` would load with the old law inside. So every kernel caches under a directory named by
one digest of all of ``KERNEL_SOURCES``: a change to any of them compiles afresh, and no stale code can run.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

#: Every module that compiles a kernel with ``jit``, relative to the repository root (tests/test_fast_law.py
#: checks that no module is missing), and this one.
KERNEL_SOURCES = (
    "common/chain_dynamics.py",
    "common/jit.py",
    "common/rotation_kernel.py",
    "services/controller/kernel.py",
    "services/controller/step_kernel.py",
    "services/ft_estimator/kernel.py",
    "services/gateway/sim_core.py",
)

REPO_ROOT = Path(__file__).resolve().parent.parent


def source_digest(root: Path = REPO_ROOT, sources: tuple[str, ...] = KERNEL_SOURCES) -> str:
    """A short digest of the kernels' sources (name and content of each, in order)."""
    digest = hashlib.sha256()
    for name in sources:
        path = root / name
        content = path.read_bytes() if path.is_file() else b"(missing)"  # an odd install still imports
        digest.update(name.encode() + b"\0" + content + b"\0")
    return digest.hexdigest()[:16]


def cache_dir(base: str | None = None) -> Path:
    """Where the kernels of these sources cache: ``NUMBA_CACHE_DIR`` (or the user's cache directory), then one
    directory per source digest."""
    base = base or os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "impedance-stack", "numba")
    return Path(base) / source_digest()


try:
    import numba

    COMPILED = True
    # Read by numba when each kernel is decorated, so set before the kernel modules (which import jit) load.
    # It is numba's global setting: this process compiles no other numba code.
    numba.config.CACHE_DIR = str(cache_dir())
    jit = numba.njit(cache=True, nogil=True)
except ImportError:
    COMPILED = False

    def jit(fn):
        return fn
