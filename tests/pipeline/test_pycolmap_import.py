"""A process that has imported pycolmap still ends on SIGTERM.

pycolmap installs glog's failure-signal handler; a SIGTERM that lands while the process is in
malloc makes that handler deadlock (it allocates), leaving the process alive: measured 2 of 5
tries with this test's busy loop and a plain ``import pycolmap``.
"""

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BUSY = "while True:\n    blocks = [bytearray(3000) for _ in range(2000)]\n"   # mostly in malloc


IMPORTS = {
    "readers": "import pipeline.scene.readers.colmap",
    "workspace": "import pipeline.colmap_workspace",
    # first imported in another thread, as in a Dask worker's task thread
    "thread": "import importlib, threading\nt = threading.Thread(target=importlib.import_module, "
              "args=('pipeline.scene.readers.colmap',))\nt.start()\nt.join()",
}


@pytest.mark.parametrize("how", sorted(IMPORTS))
def test_sigterm_ends_a_busy_process_that_imported_pycolmap(how):
    for _ in range(6):
        code = f"{IMPORTS[how]}\nprint('ready', flush=True)\n{BUSY}"
        proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL)
        try:
            assert proc.stdout.readline().strip() == b"ready"
            time.sleep(0.3)
            proc.terminate()
            assert proc.wait(timeout=20) == -signal.SIGTERM
        finally:
            proc.kill()
            proc.wait()
