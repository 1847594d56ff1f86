"""What C libraries print to stderr, caught: libjpeg's "Corrupt JPEG data: ...", libpng's "libpng error: ...",
OpenCV's own warnings. They write to file descriptor 2 directly, past Python's sys.stderr, so a damaged image
would put lines of their own between ours. Around a decode, fd 2 points at an in-memory file; what was written
there comes back as text, and the caller turns it into its one-line error naming the file.

    with c_stderr() as printed:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if printed():                      # e.g. "Corrupt JPEG data: 731 extraneous bytes before marker 0xd9"
        raise SourceError(f"{where}: damaged JPEG ({printed()})")

The cost is a handful of system calls per decode (microseconds, against a millisecond for a JPEG).
"""

from __future__ import annotations

import os
import re
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager

_LOCK = threading.Lock()  # fd 2 is process-wide: one redirection at a time
_SINK: tuple[int, int] | None = None  # (pid, fd): a forked worker makes its own


def _sink() -> int:
    global _SINK
    if _SINK is None or _SINK[0] != os.getpid():
        fd = os.memfd_create("dpr-c-stderr") if hasattr(os, "memfd_create") else os.open(os.devnull, os.O_RDWR)
        _SINK = (os.getpid(), fd)
    return _SINK[1]


# what the codecs print (libjpeg, libpng, OpenCV's imdecode); any other line is another thread's and is passed on
CODEC_LINE = re.compile(r"jpeg|libpng|\bpng\b|corrupt|premature end|marker|huffman|imdecode|bogus|crc", re.I)


@contextmanager
def c_stderr() -> Iterator[Callable[[], str]]:
    """Redirect fd 2 while the block runs; yields a function returning what the codecs printed (one line).
    Lines that do not look like a codec's (another thread's progress bar or log) are written to the real stderr
    afterwards. Without a usable fd 2 (closed), the block runs unredirected."""
    text = ""

    def printed() -> str:
        return text

    with _LOCK:
        try:
            sys.stderr.flush()
        except (AttributeError, ValueError, OSError):
            pass
        saved = None
        try:
            try:
                sink = _sink()
                if hasattr(os, "memfd_create"):
                    os.ftruncate(sink, 0)
                os.lseek(sink, 0, os.SEEK_SET)
                saved = os.dup(2)
                os.dup2(sink, 2)
            except OSError:
                if saved is not None:
                    os.close(saved)
                saved = None
            yield printed
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                size = os.lseek(sink, 0, os.SEEK_END)
                if size and hasattr(os, "memfd_create"):
                    os.lseek(sink, 0, os.SEEK_SET)
                    raw = os.read(sink, size).decode("utf-8", "replace")
                    codec = [ln for ln in raw.splitlines() if CODEC_LINE.search(ln)]
                    other = [ln for ln in raw.splitlines() if ln.strip() and not CODEC_LINE.search(ln)]
                    text = " ".join(" ".join(codec).split())[:500]
                    if other:
                        os.write(saved, ("\n".join(other) + "\n").encode())
                os.close(saved)
