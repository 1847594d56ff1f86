"""Where sources are read from and outputs published to: a local path or any fsspec URL.

    as_path("/data/scannet")          -> pathlib.Path
    as_path("file:///data/scannet")   -> pathlib.Path (the same folder)
    as_path("s3://bucket/scannet")    -> a UPath (universal_pathlib): pathlib's interface over fsspec's S3 filesystem

A URL's store needs its fsspec package (s3fs for s3://, gcsfs for gs://, ...) and its usual credentials (for
S3: AWS_* variables or a profile; AWS_ENDPOINT_URL for a store other than AWS). Anything the store answers with
(not found, no credentials, access denied, an unknown protocol) becomes one line naming the URL:
`storage_errors`.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Iterator

from .errors import DprDataError

LOCAL_PROTOCOLS = ("file", "local")


def is_url(path: str | os.PathLike) -> bool:
    """True for a URL of a store other than the local filesystem (s3://, gs://, memory://, ...)."""
    protocol = getattr(path, "protocol", None)  # a UPath
    if protocol is not None:
        return protocol not in ("", *LOCAL_PROTOCOLS)
    s = os.fspath(path)
    return "://" in s and s.split("://", 1)[0].lower() not in LOCAL_PROTOCOLS


def location(path: str | os.PathLike) -> str:
    """A folder or fsspec URL in one canonical form, to tell whether two spellings name the same place: a local
    path made absolute and resolved (symlinks, `..`, the working directory), `file://` URLs as local paths, other
    URLs with the scheme lower-cased and a trailing slash removed (inside an object store's key every character
    counts)."""
    s = str(path) if hasattr(path, "protocol") else os.fspath(path)  # a UPath's str is its URL
    if "://" in s:
        from fsspec.core import split_protocol

        protocol, rest = split_protocol(s)
        protocol = (protocol or "").lower()
        if protocol not in ("file", "local"):
            return f"{protocol}://" + rest.rstrip("/")  # "a//b" and "a/b" are different object-store keys
        s = rest
    return str(Path(s).expanduser().resolve())


def as_path(path: str | os.PathLike, error: type[DprDataError] = DprDataError):
    """A local path as pathlib.Path (file:// URLs too), any other URL as a UPath; `error` for a URL fsspec
    cannot open (an unknown protocol, its package not installed)."""
    if hasattr(path, "protocol") and is_url(path):
        return path
    s = os.fspath(path)
    if "://" not in s:
        return Path(s)
    protocol, rest = s.split("://", 1)
    if protocol.lower() in LOCAL_PROTOCOLS:
        return Path(rest)
    from upath import UPath

    with storage_errors(s, error):
        return UPath(s)


def check_in_process(path, workers: int, engine: str, option: str) -> str | None:
    """Why a source on memory:// cannot be read by worker processes (its store lives in this process), or None."""
    s = str(path)
    if s.lower().startswith("memory://") and (workers != 1 or engine != "local"):
        return f"{s}: a memory:// store lives in this process only: read it with --workers 1 --engine local ({option})"
    return None


def describe(e: BaseException) -> str:
    """What a store's exception means, in words."""
    name = type(e).__name__
    if isinstance(e, FileNotFoundError):
        return "not found"
    if isinstance(e, PermissionError):
        return f"access denied (check the credentials and the store's permissions): {e}"
    if name in ("NoCredentialsError", "PartialCredentialsError", "DefaultCredentialsError"):
        return "no credentials for this store (for S3: AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY or AWS_PROFILE)"
    if isinstance(e, ImportError):
        return f"the package for this protocol is not installed ({e}; e.g. pip install s3fs)"
    if isinstance(e, NotImplementedError):
        return "this store does not support the operation (read-only?)"
    text = str(e).splitlines()[0] if str(e) else ""
    return f"{name}: {text}" if text else name


STORE_ERRORS = (OSError, ValueError, ImportError, NotImplementedError)
CLIENT_MODULES = ("botocore", "aiobotocore", "s3fs", "gcsfs", "google", "aiohttp", "adlfs", "azure", "fsspec")


def _from_a_store_client(e: BaseException) -> bool:
    return any(type(c).__module__.split(".")[0] in CLIENT_MODULES for c in (e, e.__cause__, e.__context__)
               if c is not None)


@contextmanager
def storage_errors(url: str, error: type[DprDataError], what: str = "") -> Iterator[None]:
    """For a URL: what its store raises inside the block (not found, no credentials, access denied, a missing
    package, ...) as one `error` line naming `url`. Our own errors pass; a local path's errors pass unchanged (its
    callers name them)."""
    try:
        yield
    except DprDataError:
        raise
    except Exception as e:
        if not is_url(url) or not (isinstance(e, STORE_ERRORS) or _from_a_store_client(e)):
            raise
        raise error(f"{url}: {what + ': ' if what else ''}{describe(e)}") from None


def open_ranged(path, size_hint: int | None = None) -> BinaryIO:
    """A binary file for random access: a plain unbuffered file locally; on a store, every read() one range
    request for exactly the bytes asked (no read-ahead), so a reader that seeks (a .sens's frame headers and the
    payloads it wants) transfers only those bytes, never the whole object."""
    if not is_url(path):
        return open(path, "rb", buffering=0)
    return path.fs.open(path.path, "rb", cache_type="none", size=size_hint)


def open_cached(path, block_size: int = 4 * 2**20) -> BinaryIO:
    """A binary file for many small reads (HDF5): blocks of `block_size` fetched by range and kept."""
    if not is_url(path):
        return open(path, "rb")
    return path.fs.open(path.path, "rb", cache_type="blockcache", block_size=block_size)


def identity(path) -> tuple:
    """What tells a file apart from one that replaced it at the same place (inode and mtime locally; size and
    ETag / mtime / generation on a store)."""
    if not is_url(path):
        st = os.stat(path)
        return (st.st_ino, st.st_mtime_ns)
    info = path.fs.info(path.path)
    return (info.get("size"), str(info.get("ETag") or info.get("etag") or info.get("mtime") or info.get("generation")
                                  or info.get("LastModified") or info.get("created")))
