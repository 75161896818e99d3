import gzip
import math
import os
import zlib

import numpy as np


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


_GZIP_MAGIC = b"\x1f\x8b"


def read_text(path: str | os.PathLike) -> str:
    """The text of a motion-capture file, gunzipped if it is gzip (by its magic bytes, whatever its name).

    The one place the readers open files. Undecodable bytes become U+FFFD; an unreadable file or a broken
    gzip stream raises `MotionFileError` naming the file.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
        if data[:2] == _GZIP_MAGIC:
            data = gzip.decompress(data)
    except (OSError, EOFError, zlib.error) as error:
        reason = getattr(error, "strerror", None) or error
        raise MotionFileError(path, None, f"cannot read the file ({reason})") from error
    return data.decode("utf-8", errors="replace")


def read_text_lines(path: str | os.PathLike) -> list[str]:
    """The lines of a text file (or its gzip), for the readers: any of LF, CRLF, CR."""
    return read_text(path).replace("\r\n", "\n").replace("\r", "\n").split("\n")


def plain_name(path: str | os.PathLike) -> str:
    """The file's name without a trailing `.gz`: `16_11.amc.gz` -> `16_11.amc`."""
    name = os.path.basename(path)
    return name[:-3] if name.lower().endswith(".gz") else name


def parse_number(path, line: int, token: str, what: str) -> float:
    """`float(token)`, or a `MotionFileError` naming `what` if it is not a finite number."""
    try:
        value = float(token)
    except ValueError:
        raise MotionFileError(path, line, f"{what}: {token!r} is not a number") from None
    if not math.isfinite(value):
        raise MotionFileError(path, line, f"{what}: {token!r} is not a finite number")
    return value


def parse_count(path, line: int, token: str, what: str, *, positive: bool = False) -> int:
    """`int(token)` for a token of ASCII digits only, or a `MotionFileError` naming `what`.

    `str.isdigit` also accepts superscripts and other Unicode digits (`"²"`), which `int` then rejects.
    """
    if not (token.isascii() and token.isdigit()) or (positive and int(token) == 0):
        kind = "a positive count" if positive else "a count"
        raise MotionFileError(path, line, f"{what}: {token!r} is not {kind}")
    return int(token)


def check_reach(path, translations, end_site_offsets, frame_lines: list[int]) -> None:
    """A `MotionFileError` at the first frame whose joint positions could overflow to infinity.

    Forward kinematics only rotates and adds the local translations, so every joint's and end site's
    distance from the origin is at most `Σ_j |t_j| + Σ_e |o_e|` (1-norms, `translations` `(T, J, 3)` with the
    root's world position in column 0). Finite numbers in the file can still overflow (a length of 1e300 in
    units of 1e-10); this bound being finite guarantees finite positions without computing them.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        reach = np.abs(translations).sum(axis=(1, 2)) + np.abs(end_site_offsets).sum()
    bad = ~np.isfinite(reach)
    if bad.any():
        frame = int(np.argmax(bad))
        raise MotionFileError(
            path,
            frame_lines[frame],
            f"frame {frame + 1}: joint positions overflow (translations too large for float64 once scaled)",
        )
