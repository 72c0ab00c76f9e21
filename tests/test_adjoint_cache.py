"""The loop's adjoint kernel has a file of its own (``task/adjoint.py``) but is compiled
from ``task/kernels.py``'s helpers: numba's on-disk cache must miss when ``kernels.py``
changes, so its cache key holds that file's digest."""

from __future__ import annotations

import hashlib
from pathlib import Path

from mu2e_ablate.task import adjoint, kernels


def test_the_adjoints_cache_key_moves_with_the_source_of_kernels_py():
    kernel = adjoint.closed_loop_adjoint
    assert kernel.py_func.__closure__ is not None, "the digest is not in the closure"
    cells = [cell.cell_contents for cell in kernel.py_func.__closure__]
    assert cells == [hashlib.sha256(Path(kernels.__file__).read_bytes()).hexdigest()]
    codegen = kernel.targetctx.codegen()
    key = kernel._cache._index_key((), codegen)  # what numba's index looks a compile up by
    assert adjoint._compiled(adjoint.KERNELS_SOURCE)._cache._index_key((), codegen) == key
    assert adjoint._compiled("kernels.py edited")._cache._index_key((), codegen) != key
