"""The web tests share tests/live_server.py with the load-test tests."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parents[1]))
