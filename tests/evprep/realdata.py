"""Where the real recordings are: ``../shared/realdata`` beside the project root (CI has it there).

``EVPREP_REALDATA`` points elsewhere (a git worktree one level deeper than the clone, for instance).
"""

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
REALDATA = Path(os.environ.get("EVPREP_REALDATA", ROOT / ".." / "shared" / "realdata"))


def real_file(relative: str) -> Path:
    """A file of the realdata folder; a missing folder fails loudly (it is part of the test setup)."""
    path = REALDATA / relative
    if not path.exists():
        pytest.fail(f"real recording {path} not found; the realdata folder belongs beside the project root "
                    "(or set EVPREP_REALDATA)")
    return path
