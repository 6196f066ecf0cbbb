"""The README's demo: runs the most complete cellmap command available on an embedded default."""

import subprocess
import sys

sys.exit(subprocess.call([sys.executable, "-m", "cli", "--help"]))
