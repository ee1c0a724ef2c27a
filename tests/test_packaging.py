"""The package builds and imports without deprecation warnings: what ``pip install`` prints
in ``make demo`` today is what stops working when setuptools or a dependency drops it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# Warnings the build backend prints (setuptools: BuildBackendWarning, SetuptoolsDeprecationWarning)
_BUILD_WARNING = re.compile(r"(Deprecat|BuildBackendWarning|no longer be supported)", re.I)


def test_the_wheel_builds_without_deprecation_warnings(tmp_path):
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-cache-dir",
                           "-w", str(tmp_path), str(ROOT)], capture_output=True, text=True,
                          timeout=300)
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert list(tmp_path.glob("d2hc-*.whl")), output
    warnings = [line for line in output.splitlines() if _BUILD_WARNING.search(line)]
    assert not warnings, "\n".join(warnings)


def test_the_modules_import_with_deprecation_warnings_as_errors():
    modules = ["pipeline", "pipeline.cli", "pipeline.runner.driver", "pipeline.report",
               "pipeline.io.las", "pipeline.io.geotiff", "model", "fusion", "tiling"]
    code = "import importlib\nfor m in %r:\n    importlib.import_module(m)\n" % modules
    done = subprocess.run([sys.executable, "-W", "error::DeprecationWarning",
                           "-W", "error::PendingDeprecationWarning", "-W", "error::FutureWarning",
                           "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert done.returncode == 0, done.stderr
