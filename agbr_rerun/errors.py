"""One exception family for everything the package refuses to read or compute."""

from __future__ import annotations

from os import PathLike


class AgbrError(Exception):
    """Base class of every error this package raises on purpose."""


class MocapFormatError(AgbrError, ValueError):
    """A mocap or MCAP file that is malformed, truncated or mislabelled.

    The message always names the file, and the line (1-based, as an editor shows it) or the frame
    when the problem sits at one place.
    """

    def __init__(
        self,
        path: str | PathLike[str] | None,
        problem: str,
        *,
        line: int | None = None,
        frame: int | None = None,
    ) -> None:
        self.path = None if path is None else str(path)
        self.problem = problem
        self.line = line
        self.frame = frame
        where = self.path or "<input>"
        if line is not None:
            where += f":{line}"
        if frame is not None:
            where += f" (frame {frame})"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):  # keep the fields when the error crosses a process pool
        return (_rebuild_format_error, (self.path, self.problem, self.line, self.frame))


def _rebuild_format_error(path, problem, line, frame) -> MocapFormatError:
    return MocapFormatError(path, problem, line=line, frame=frame)


class ModelError(AgbrError, ValueError):
    """Bad input to a model (wrong feature count, NaN, too few samples) or a bad model file."""


def warning_line(message, category, filename, lineno, line=None) -> str:
    """A warning as the command line prints it (`warnings.formatwarning`), its batch tasks' included (their
    workers send their warnings back with their results): one line with its message, which names the
    file, and no source line of ours."""
    return f"warning: {message}\n"
