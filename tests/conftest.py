"""Shared fixtures: the real images of ../shared/data (skipped with a reason where absent) and the example image."""

import signal
import subprocess
import sys
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = PROJECT_ROOT.parent / "shared" / "data"

# A suite started in the background of a non-interactive shell (`nohup make test &`) inherits SIGINT ignored, and
# Python then installs no KeyboardInterrupt handler, here or in the runs the tests start: the Ctrl-C tests would
# test nothing and fail. They test what a terminal's Ctrl-C does, so Ctrl-C is made to act as in a terminal (a
# caught signal is reset to its default in the processes started from here).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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
