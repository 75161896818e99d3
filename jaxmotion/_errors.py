import math
import os
import pathlib


class MotionFileError(ValueError):
    """A motion-capture file that cannot be read: names the file and, where known, the line.

    **Attributes:**

    - `path`: the file, as given to the reader.
    - `line`: the 1-based line number of the problem, or `None` when it concerns the whole file.
    - `reason`: the problem, without the location.
    """

    def __init__(self, path: str | os.PathLike, line: int | None, reason: str):
        self.path = str(path)
        self.line = line
        self.reason = reason
        where = self.path if line is None else f"{self.path}, line {line}"
        super().__init__(f"{where}: {reason}")


def read_text_lines(path: str | os.PathLike) -> list[str]:
    """The lines of a text file, for the readers: any of LF, CRLF, CR; undecodable bytes become U+FFFD."""
    try:
        data = pathlib.Path(path).read_bytes()
    except OSError as error:
        raise MotionFileError(path, None, f"cannot read the file ({error.strerror or error})") from error
    text = data.decode("utf-8", errors="replace")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def parse_number(path, line: int, token: str, what: str) -> float:
    """`float(token)`, or a `MotionFileError` naming `what` if it is not a finite number."""
    try:
        value = float(token)
    except ValueError:
        raise MotionFileError(path, line, f"{what}: {token!r} is not a number") from None
    if not math.isfinite(value):
        raise MotionFileError(path, line, f"{what}: {token!r} is not a finite number")
    return value
