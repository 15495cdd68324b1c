"""The one switch for compiled kernels: ``jit`` compiles with numba (cached on disk, GIL released) when numba is
installed, and is the identity otherwise, so a kernel's maths is one text either way. ``COMPILED`` says which;
a caller whose loop needs the speed falls back to its readable reference formulation when it is False."""

from __future__ import annotations

try:
    import numba

    COMPILED = True
    jit = numba.njit(cache=True, nogil=True)
except ImportError:
    COMPILED = False

    def jit(fn):
        return fn
