"""Without chromium every browser test is reported as skipped, each with its reason (issue 18 item 10)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_each_browser_test_is_reported_skipped_without_chromium():
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["HVSLAB_CHROMIUM"] = "/nonexistent/chromium"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           "tests/webapp/test_browser.py"], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    tests = len(re.findall(r"^def test_", (ROOT / "tests/webapp/test_browser.py").read_text(), re.M))
    assert tests >= 7
    assert f"{tests} skipped" in proc.stdout, proc.stdout[-2000:]
    assert proc.stdout.count("/nonexistent/chromium is not installed") == tests, proc.stdout[-2000:]
