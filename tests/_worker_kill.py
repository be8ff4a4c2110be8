"""Worker processes that really die, injected from the test side: a `sitecustomize.py` on PYTHONPATH that
every Python process started with that environment imports at start-up. It adds an audit hook that, in a
spawned worker process (a local pool's or a Dask nanny's child; never a process started directly, such as
the CLI), writes a few bytes into the temporary file of a chosen output and then SIGKILLs its own process:
a worker dying mid-write, as the out-of-memory killer would end it. Nothing in the package knows."""

from __future__ import annotations

import os
from pathlib import Path

_SITECUSTOMIZE = """\
import multiprocessing
import os
import signal
import sys

_OUTPUTS = {outputs!r}  # output file names whose worker dies whenever it starts writing them
_dying = False


def _hook(event, args):
    global _dying
    if event != "open" or _dying or not args or not isinstance(args[0], str) or not args[0].endswith(".tmp"):
        return
    name = os.path.basename(args[0])
    if not any(name.startswith("." + out + ".") for out in _OUTPUTS):
        return
    if multiprocessing.parent_process() is None:  # not a spawned worker
        return
    _dying = True
    fd = os.open(args[0], os.O_CREAT | os.O_WRONLY, 0o600)
    os.write(fd, b"partial")
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


sys.addaudithook(_hook)
"""


def worker_kill_path(folder: Path, outputs: set[str]) -> str:
    """Write the sitecustomize into `folder` and return a PYTHONPATH value that loads it (before the
    current PYTHONPATH). `outputs`: output file names (e.g. "t0.mcap") whose worker dies mid-write."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(_SITECUSTOMIZE.format(outputs=set(outputs)), encoding="utf-8")
    return os.pathsep.join([str(folder), *filter(None, [os.environ.get("PYTHONPATH")])])
