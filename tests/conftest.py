import os
from pathlib import Path

import pytest

# Two shared cores: keep every library to one thread per test process.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
# No test starts a background compile of the MPC's functions (10-40 s of a core each, outliving
# pytest); tests/planning/test_codegen.py compiles small problems into a folder of its own. The
# compiled and interpreted functions agree bitwise, so nothing else depends on it.
os.environ.setdefault("SOTIF_MPC_COMPILE", "off")
# A Ray cluster a test starts stays on this machine (127.0.0.1) and reports nothing (read on import).
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"

requires_shared = pytest.mark.skipif(
    not SHARED.is_dir(), reason=f"needs the shared test data at {SHARED} (present in CI, absent in a user's clone)"
)


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"needs the shared test data at {SHARED}")
    return SHARED
