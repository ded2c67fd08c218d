"""The research scripts' tests: ``python -m pytest research/tests`` from the repository root
(``make test`` runs ``test/`` only)."""
from pathlib import Path

import pytest

from hregnet_core.config import shared_folder


@pytest.fixture(scope="session")
def official_feats() -> Path:
    """The authors' KITTI feature weights in the shared folder (external test data)."""
    path = shared_folder() / "weights" / "official" / "kitti_feats.pth"
    if not path.is_file():
        pytest.skip(f"the official feature weights are not at {path}; set HREGNET_SHARED")
    return path
