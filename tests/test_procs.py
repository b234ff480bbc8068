"""The tests' runner of outside programs (tests/procs.py) cannot hang the suite."""

import subprocess
import sys
import time

from procs import run_group


def test_a_program_past_its_timeout_is_killed_with_its_children():
    """A program whose child holds its output open (as a browser's renderers do) and never ends:
    after the timeout both are killed and the call returns, with what it printed."""
    script = "import subprocess, sys, time; print('started', flush=True); subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']); time.sleep(120)"
    t0 = time.time()
    r, tail = run_group([sys.executable, "-c", script], timeout=2)
    assert r is None and "started" in tail
    assert time.time() - t0 < 30
    left = subprocess.run(["pgrep", "-f", r"time\.sleep\(120\)"], capture_output=True, text=True).stdout.split()
    assert not left, f"processes left behind: {left}"


def test_a_program_that_ends_gives_its_output_and_status():
    r, tail = run_group(
        [sys.executable, "-c", "import sys; print('out'); print('err', file=sys.stderr); sys.exit(3)"], timeout=60
    )
    assert tail == "" and r.returncode == 3 and r.stdout == "out\n" and r.stderr == "err\n"
