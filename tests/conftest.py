import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import ergodic_sddp  # noqa: E402,F401  (enables float64 before any test builds arrays)
