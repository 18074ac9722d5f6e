"""Truth-model physics as pure functions over scalars or arrays (SI units unless stated).

These functions belong to the testbed (the 'truth'). The twin has its own, simpler
model in :mod:`flocktwin.twin` and must not import from here.
"""

from flocktwin import _jit  # noqa: F401  (places the numba cache before any @njit)
