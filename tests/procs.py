"""Running an outside program from a test without hanging the suite.

``subprocess.run(..., capture_output=True, timeout=...)`` can block for ever after its timeout:
it kills the program, then waits for the end of its output, which the program's own children
(a browser's renderers, torchrun's ranks) still hold open. :func:`run_group` starts the program
in its own process group, writes its output to files, and kills the whole group on timeout.
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile


def run_group(cmd: list[str], timeout: float, **kwargs) -> tuple[subprocess.CompletedProcess | None, str]:
    """Run ``cmd`` (text output) -> ``(CompletedProcess, "")``, or ``(None, the tails of its
    output)`` when it ran past ``timeout`` seconds. The program's children are killed with it, and
    any it leaves behind when it ends. ``kwargs`` go to :class:`subprocess.Popen` (``env``, ``cwd``)."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, start_new_session=True, **kwargs)
        try:
            proc.wait(timeout=timeout)
            timed_out = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            timed_out = True
        try:  # children left behind by a program that has ended
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        out.seek(0)
        err.seek(0)
        o, e = out.read(), err.read()
    if timed_out:
        return None, f"stdout: {o[-1500:]!r} stderr: {e[-1500:]!r}"
    return subprocess.CompletedProcess(cmd, proc.returncode, o, e), ""
