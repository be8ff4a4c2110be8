"""The environment of a subprocess under test: this process's, minus what would change what is tested."""

import os
import subprocess
import sys

#: what changes rich's width or colour (pytest-xdist workers export COLUMNS=80; CI sets FORCE_COLOR)
CONSOLE_ENV = ("COLUMNS", "LINES", "FORCE_COLOR", "TTY_COMPATIBLE", "TTY_INTERACTIVE", "NO_COLOR")


def child_env(*drop: str, **extra: str) -> dict[str, str]:
    """os.environ without RERUN (rerun-sdk's on/off switch) and the names in `drop`, plus `extra`."""
    return {k: v for k, v in os.environ.items() if k != "RERUN" and k not in drop} | extra


def run_agbr(*args, timeout: float = 300) -> subprocess.CompletedProcess:
    """`agbr ARGS...` as a user runs it off a terminal: its own interpreter, no stdin, the console variables
    dropped; output captured as text."""
    return subprocess.run(
        [sys.executable, "-m", "agbr_rerun.cli", *map(str, args)],
        capture_output=True,
        text=True,
        stdin=subprocess.DEVNULL,
        env=child_env(*CONSOLE_ENV),
        timeout=timeout,
    )
