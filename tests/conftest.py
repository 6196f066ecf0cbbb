"""Shared fixtures: the real images of ../shared/data (skipped with a reason where absent) and the example image."""

import subprocess
import sys
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = PROJECT_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The folder of real images with ground truth; skips the test when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real images not available: {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(scope="session")
def example(tmp_path_factory) -> tuple[Path, Path]:
    """The project's example image and its true labels (``examples/make_example_image.py``), made once; read only."""
    folder = tmp_path_factory.mktemp("example")
    subprocess.run([sys.executable, str(PROJECT_ROOT / "examples" / "make_example_image.py"),
                    str(folder / "example.tif")], check=True, capture_output=True)
    return folder / "example.tif", folder / "example_labels.tif"
