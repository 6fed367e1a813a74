"""The load-test tests share tests/live_server.py with the browser tests."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[2]))
