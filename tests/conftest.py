import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402
import pytest  # noqa: E402

import ergodic_sddp  # noqa: E402,F401  (enables float64 before any test builds arrays)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    XLA's CPU backend maps about 950 memory regions per compiled solver (measured: 428 -> 4510
    maps after four solver shapes, 641 after jax.clear_caches()), and Linux refuses new maps past
    vm.max_map_count = 65530: the suite, one process compiling a few hundred programs, then
    crashed inside XLA's compiler (SIGSEGV or abort, in tests/test_sweep.py's serial fixture)."""
    yield
    jax.clear_caches()
