"""Object-store URIs wherever a path is taken: ``s3://bucket/prefix``, ``gs://bucket/prefix``
or a local path, through :mod:`pyarrow.fs`.

:func:`as_path` returns a :class:`pathlib.Path` for a local path (unchanged: no
normalisation, so local behaviour is what it was) and a :class:`RemotePath` for a URI. A
:class:`RemotePath` has the part of ``Path``'s interface the readers and writers use
(``/``, ``name``, ``stem``, ``suffix``, ``parent``, ``exists()``, ``is_file()``,
``iterdir()``, ``glob()``, ``open()``, ``read_bytes()``, ``write_text()``, ...), so code
written against ``Path`` reads and writes buckets as well. It is not ``os.PathLike``:
``open(remote)``, ``np.save(remote)`` or ``Path(remote)`` raise ``TypeError`` rather than
writing to a local folder named ``s3:``.

Credentials and endpoint come from the standard variables only, so an S3-compatible server
needs no option of ours: ``AWS_ENDPOINT_URL`` (or ``AWS_ENDPOINT_URL_S3``),
``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_REGION`` (or
``AWS_DEFAULT_REGION``), then the AWS SDK's usual chain (``~/.aws``, instance metadata);
for ``gs://``, Google's application default credentials
(``GOOGLE_APPLICATION_CREDENTIALS``).

Writes are atomic on both: a local file is written to a temporary sibling and renamed
(:mod:`logosp.utils.atomic`); an object is uploaded from memory by one request (a single PUT,
or a multipart upload that is only visible once completed), so a reader sees the old object
or the new one and a killed writer leaves nothing. An object store has no folders:
``mkdir`` does nothing and a "directory" is a key prefix with objects under it.

Failures name the URI and the cause on one line (:func:`check_uri`): a bucket that does not
exist, credentials the server refuses, an endpoint that cannot be reached.
"""

from __future__ import annotations

import fnmatch
import hashlib
import io
import os
import re
import tempfile
import urllib.parse
from pathlib import Path, PurePosixPath
from types import SimpleNamespace
from typing import Iterator, Optional, Union

from logosp.exceptions import CorruptFileError, InputError, LogospError, WriteError

__all__ = ["ENV_VARS", "RemotePath", "as_path", "check_uri", "describe_error", "filesystem", "is_uri",
           "join", "local_copy", "open_input", "read_bytes", "write_bytes", "write_text"]

#: The variables that say where the object stores are and who we are to them (what a job's
#: Ray workers get from its driver, :func:`logosp.distributed.logging.ray_init_kwargs`).
ENV_VARS = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_ACCESS_KEY_ID",
            "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AWS_REGION", "AWS_DEFAULT_REGION",
            "AWS_PROFILE", "AWS_EC2_METADATA_DISABLED", "GOOGLE_APPLICATION_CREDENTIALS",
            "STORAGE_EMULATOR_HOST", "LOGOSP_CACHE")
_URI = re.compile(r"^(s3|gs|gcs)://", re.IGNORECASE)
#: The error codes of the AWS SDK (and Google's) in pyarrow's messages -> what they mean.
_CAUSES = (
    (("NETWORK_CONNECTION", "curlCode", "Could not connect", "Couldn't connect",
      "Connection refused", "Timeout was reached"), "cannot reach the endpoint {endpoint}"),
    (("NO_SUCH_BUCKET", "NoSuchBucket"), "bucket {bucket!r} does not exist"),
    (("SIGNATURE_DOES_NOT_MATCH", "INVALID_ACCESS_KEY_ID", "InvalidAccessKeyId",
      "SignatureDoesNotMatch", "UNRECOGNIZED_CLIENT", "InvalidToken"),
     "the server refused the credentials (check AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY)"),
    (("ACCESS_DENIED", "AccessDenied", "PERMISSION_DENIED", "Forbidden"),
     "access denied (check the credentials and the bucket's permissions)"),
    (("UNAUTHENTICATED", "Could not create a OAuth2 access token"),
     "no usable Google credentials (set GOOGLE_APPLICATION_CREDENTIALS)"),
)
PathLike = Union[str, os.PathLike, "RemotePath"]


def is_uri(path) -> bool:
    """Whether ``path`` is an object-store URI (``s3://``, ``gs://``) or a :class:`RemotePath`.

    Examples
    --------
    >>> is_uri("s3://bucket/runs"), is_uri("/data/runs"), is_uri("runs/s3:/x")
    (True, False, False)
    """
    return isinstance(path, RemotePath) or (isinstance(path, str) and bool(_URI.match(path)))


def as_path(path: PathLike):
    """``path`` as a :class:`RemotePath` (a URI) or a :class:`pathlib.Path` (anything else,
    unchanged: relative paths stay relative)."""
    if is_uri(path):
        return path if isinstance(path, RemotePath) else RemotePath(path)
    return Path(path)


def join(base: PathLike, *parts: str):
    """``as_path(base).joinpath(*parts)``."""
    return as_path(base).joinpath(*parts)


def _endpoint() -> Optional[str]:
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")


_FILESYSTEMS: dict = {}


def filesystem(scheme: str):
    """The process's ``pyarrow.fs`` file system of ``scheme`` (``"s3"`` or ``"gs"``), made
    from the environment (module docstring); made anew when those variables change."""
    import pyarrow.fs as pafs

    env = os.environ
    if scheme == "s3":
        key = ("s3", _endpoint(), env.get("AWS_REGION"), env.get("AWS_DEFAULT_REGION"),
               env.get("AWS_ACCESS_KEY_ID"), env.get("AWS_SECRET_ACCESS_KEY"),
               env.get("AWS_SESSION_TOKEN"))
    else:
        key = ("gs", env.get("GOOGLE_APPLICATION_CREDENTIALS"), env.get("STORAGE_EMULATOR_HOST"))
    fs = _FILESYSTEMS.get(key)
    if fs is not None:
        return fs
    if scheme == "s3":
        kw: dict = {"connect_timeout": 10.0, "request_timeout": 120.0}
        endpoint = _endpoint()
        if endpoint:
            u = urllib.parse.urlsplit(endpoint if "://" in endpoint else f"https://{endpoint}")
            kw.update(endpoint_override=u.netloc + u.path.rstrip("/"), scheme=u.scheme or "https")
        region = env.get("AWS_REGION") or env.get("AWS_DEFAULT_REGION")
        if region:
            kw["region"] = region
        fs = pafs.S3FileSystem(**kw)
    else:
        fs = pafs.GcsFileSystem()
    _FILESYSTEMS.clear()  # one per process: the environment's current settings
    _FILESYSTEMS[key] = fs
    return fs


def describe_error(exc: BaseException, path: "RemotePath") -> str:
    """The cause of an object-store error, on one line, in words (a missing bucket, refused
    credentials, an unreachable endpoint), else the error's own text."""
    text = " ".join(str(exc).split())
    endpoint = _endpoint() or ("storage.googleapis.com" if path.scheme == "gs" else "AWS S3")
    for codes, cause in _CAUSES:
        if any(c in text for c in codes):
            return cause.format(endpoint=endpoint, bucket=path.bucket)
    return text


class RemotePath:
    """An object-store location, ``s3://bucket/key`` or ``gs://bucket/key``, with the part of
    :class:`pathlib.Path`'s interface the readers and writers use (module docstring).

    Parameters
    ----------
    uri : str or RemotePath
        ``s3://bucket[/prefix...]`` (``gcs://`` is read as ``gs://``); repeated and trailing
        slashes are dropped.

    Examples
    --------
    >>> p = RemotePath("s3://bucket/runs//a/") / "metrics.json"
    >>> str(p), p.name, p.suffix, str(p.parent), p.bucket
    ('s3://bucket/runs/a/metrics.json', 'metrics.json', '.json', 's3://bucket/runs/a', 'bucket')
    """

    __slots__ = ("scheme", "key")

    def __init__(self, uri):
        if isinstance(uri, RemotePath):
            self.scheme, self.key = uri.scheme, uri.key
            return
        text = str(uri)
        m = _URI.match(text)
        if m is None:
            raise InputError(f"{text}: not an object-store URI (expected s3://bucket/prefix or "
                             "gs://bucket/prefix)")
        parts = [p for p in text[m.end():].split("/") if p]
        if not parts:
            raise InputError(f"{text}: no bucket in the URI (expected {m.group(1)}://bucket/prefix)")
        if any(p in (".", "..") for p in parts):
            raise InputError(f"{text}: '.' and '..' are not allowed in an object-store URI")
        self.scheme = "gs" if m.group(1).lower() in ("gs", "gcs") else "s3"
        self.key = "/".join(parts)

    # ---------------------------------------------------------------------- pure parts
    @property
    def bucket(self) -> str:
        return self.key.split("/", 1)[0]

    @property
    def name(self) -> str:
        return self.key.rsplit("/", 1)[-1]

    @property
    def stem(self) -> str:
        return PurePosixPath(self.name).stem

    @property
    def suffix(self) -> str:
        return PurePosixPath(self.name).suffix

    @property
    def suffixes(self) -> list:
        return PurePosixPath(self.name).suffixes

    @property
    def parts(self) -> tuple:
        return (f"{self.scheme}://", *self.key.split("/"))

    @property
    def parent(self) -> "RemotePath":
        head = self.key.rsplit("/", 1)[0] if "/" in self.key else self.key
        return RemotePath(f"{self.scheme}://{head}")

    def joinpath(self, *others) -> "RemotePath":
        key = self.key
        for o in others:
            o = o.as_posix() if isinstance(o, (PurePosixPath, Path)) else str(o)
            if is_uri(o) or o.startswith("/"):
                raise InputError(f"{self}: cannot join {o!r} (an absolute path or URI)")
            key = f"{key}/{o}"
        return RemotePath(f"{self.scheme}://{key}")

    __truediv__ = joinpath

    def with_name(self, name: str) -> "RemotePath":
        return self.parent / name

    def with_suffix(self, suffix: str) -> "RemotePath":
        return self.parent / PurePosixPath(self.name).with_suffix(suffix).name

    def relative_to(self, other) -> PurePosixPath:
        other = RemotePath(other)
        if other.scheme != self.scheme:
            raise ValueError(f"{self} is not under {other}")
        return PurePosixPath(self.key).relative_to(other.key)

    def is_relative_to(self, other) -> bool:
        try:
            self.relative_to(other)
            return True
        except ValueError:
            return False

    def as_posix(self) -> str:
        return str(self)

    def as_uri(self) -> str:
        return str(self)

    def is_absolute(self) -> bool:
        return True

    def resolve(self, strict: bool = False) -> "RemotePath":
        return self

    absolute = expanduser = resolve

    def __str__(self) -> str:
        return f"{self.scheme}://{self.key}"

    def __repr__(self) -> str:
        return f"RemotePath({str(self)!r})"

    def __fspath__(self):
        # Refused, so no local call (open, np.save, Path()) can write to a folder "s3:".
        raise TypeError(f"{self}: an object-store URI, not a local path (read and write it "
                        "through logosp.utils.fs)")

    def __eq__(self, other) -> bool:
        return isinstance(other, RemotePath) and str(self) == str(other)

    def __lt__(self, other) -> bool:
        return str(self) < str(other)

    def __hash__(self) -> int:
        return hash(str(self))

    def __reduce__(self):
        return (RemotePath, (str(self),))

    # ------------------------------------------------------------------------- I/O
    @property
    def fs(self):
        """The ``pyarrow.fs`` file system holding this object."""
        return filesystem(self.scheme)

    def _fail(self, exc: BaseException, cls=InputError, what: str = "") -> LogospError:
        return cls(f"{self}: {what}{describe_error(exc, self)}")

    def _info(self):
        try:
            return self.fs.get_file_info(self.key)
        except OSError as exc:
            raise self._fail(exc) from None

    def exists(self) -> bool:
        import pyarrow.fs as pafs

        return self._info().type != pafs.FileType.NotFound

    def is_file(self) -> bool:
        import pyarrow.fs as pafs

        return self._info().type == pafs.FileType.File

    def is_dir(self) -> bool:
        import pyarrow.fs as pafs

        return self._info().type == pafs.FileType.Directory

    def stat(self) -> SimpleNamespace:
        """``st_size`` (bytes) and ``st_mtime`` (seconds) of the object."""
        import pyarrow.fs as pafs

        info = self._info()
        if info.type == pafs.FileType.NotFound:
            raise FileNotFoundError(f"{self}: no such object")
        mtime = info.mtime.timestamp() if info.mtime is not None else 0.0
        return SimpleNamespace(st_size=info.size or 0, st_mtime=mtime)

    def _list(self, recursive: bool) -> list:
        import pyarrow.fs as pafs

        try:
            return self.fs.get_file_info(pafs.FileSelector(self.key, recursive=recursive,
                                                           allow_not_found=True))
        except OSError as exc:
            raise self._fail(exc) from None

    def iterdir(self) -> Iterator["RemotePath"]:
        """The objects and prefixes directly under this prefix (none when it is absent)."""
        for info in self._list(recursive=False):
            yield RemotePath(f"{self.scheme}://{info.path}")

    def walk_files(self) -> list:
        """``(path, size)`` of every object under this prefix, at any depth, sorted."""
        import pyarrow.fs as pafs

        return sorted((RemotePath(f"{self.scheme}://{i.path}"), i.size)
                      for i in self._list(recursive=True) if i.type == pafs.FileType.File)

    def glob(self, pattern: str) -> Iterator["RemotePath"]:
        """Paths under this prefix matching ``pattern`` component by component (``*``,
        ``?``, ``[...]`` as :mod:`fnmatch`; no ``**``)."""
        want = pattern.strip("/").split("/")
        if "**" in want:
            raise InputError(f"{self}: glob pattern {pattern!r}: '**' is not supported here")
        infos = self._list(recursive=len(want) > 1)
        for info in sorted(infos, key=lambda i: i.path):
            rel = info.path[len(self.key) + 1:].split("/")
            if len(rel) == len(want) and all(fnmatch.fnmatchcase(r, w)
                                             for r, w in zip(rel, want)):
                yield RemotePath(f"{self.scheme}://{info.path}")

    def rglob(self, pattern: str) -> Iterator["RemotePath"]:
        """Objects at any depth whose name matches ``pattern``."""
        for p, _ in self.walk_files():
            if fnmatch.fnmatchcase(p.name, pattern):
                yield p

    def open(self, mode: str = "rb", encoding: Optional[str] = None, **_):
        """A seekable file to read (``"rb"``, ``"r"``); write with :meth:`write_bytes`."""
        if mode not in ("r", "rb"):
            raise InputError(f"{self}: open mode {mode!r}: objects are written whole "
                             "(write_bytes / write_text / logosp.utils.atomic)")
        try:
            fh = self.fs.open_input_file(self.key)
        except FileNotFoundError:
            raise
        except OSError as exc:
            if "does not exist" in str(exc) and "bucket" not in str(exc).lower():
                raise FileNotFoundError(f"{self}: no such object") from None
            raise self._fail(exc) from None
        return fh if mode == "rb" else io.TextIOWrapper(fh, encoding=encoding or "utf-8")

    def read_bytes(self) -> bytes:
        import pyarrow.fs as pafs

        if self._info().type != pafs.FileType.File:
            raise FileNotFoundError(f"{self}: no such object")
        with self.open("rb") as fh:
            return fh.read()

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def write_bytes(self, data: bytes) -> int:
        """Upload ``data`` as this object in one request (atomic: old or new, never part)."""
        data = bytes(data)
        try:
            with self.fs.open_output_stream(self.key) as out:
                out.write(data)
        except OSError as exc:
            raise self._fail(exc, WriteError, "upload failed: ") from None
        return len(data)

    def write_text(self, text: str, encoding: str = "utf-8") -> int:
        return self.write_bytes(text.encode(encoding))

    def mkdir(self, mode: int = 0o777, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing to do: an object store has no folders (a prefix exists once an object
        is under it)."""

    def unlink(self, missing_ok: bool = False) -> None:
        try:
            self.fs.delete_file(self.key)
        except FileNotFoundError:
            if not missing_ok:
                raise
        except OSError as exc:
            if "does not exist" in str(exc) or "NotFound" in str(exc):
                if not missing_ok:
                    raise FileNotFoundError(f"{self}: no such object") from None
                return
            raise self._fail(exc, WriteError, "delete failed: ") from None

    def rmtree(self) -> None:
        """Delete every object under this prefix (nothing when there is none)."""
        if not self.exists():
            return
        try:
            self.fs.delete_dir(self.key)
        except OSError as exc:
            raise self._fail(exc, WriteError, "delete failed: ") from None


# ----------------------------------------------------------------------------- helpers
def open_input(path: PathLike):
    """A seekable binary file open for reading, local or remote."""
    p = as_path(path)
    return p.open("rb")


def read_bytes(path: PathLike) -> bytes:
    return as_path(path).read_bytes()


def write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` atomically: temp + rename locally, one upload on an object store."""
    from logosp.utils.atomic import atomic_write_bytes

    atomic_write_bytes(path, data)


def write_text(path: PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def check_uri(path, option: str, *, must_exist: bool = False) -> None:
    """Check that an object-store ``path`` given as ``option`` is usable, before any work:
    the endpoint answers, the bucket exists, the credentials are accepted (the prefix can be
    listed), and with ``must_exist`` that something is there. Local paths pass unchecked.

    Raises
    ------
    InputError
        One line naming the option, the URI and the cause.
    """
    if not is_uri(path):
        return
    import pyarrow.fs as pafs

    p = RemotePath(path)
    fs = p.fs
    try:
        bucket = fs.get_file_info(p.bucket)
    except OSError as head:
        # HeadBucket has no response body: a refused signature reads "access denied" there,
        # while a listing says which (wrong key, wrong secret, or a policy).
        cause = head
        try:
            fs.get_file_info(pafs.FileSelector(p.key, allow_not_found=True))
        except OSError as listed:
            cause = listed
        raise InputError(f"{option} {p}: {describe_error(cause, p)}") from None
    try:
        if bucket.type == pafs.FileType.NotFound:
            raise InputError(f"{option} {p}: bucket {p.bucket!r} does not exist at "
                             f"{_endpoint() or p.scheme}; create it or fix the URI")
        # Listing the prefix is what every stage does first: it fails on refused
        # credentials where HeadBucket may only say "access denied".
        found = fs.get_file_info(pafs.FileSelector(p.key, allow_not_found=True))
        if must_exist and not found and fs.get_file_info(p.key).type == pafs.FileType.NotFound:
            raise InputError(f"{option} {p}: nothing there (no object at or under this URI)")
    except LogospError:
        raise
    except OSError as exc:
        raise InputError(f"{option} {p}: {describe_error(exc, p)}") from None


def cache_dir() -> Path:
    """This node's cache of fetched objects: ``$LOGOSP_CACHE``, else ``logosp-cache`` in the
    node's temporary folder (what Ray workers on the node share)."""
    return Path(os.environ.get("LOGOSP_CACHE") or Path(tempfile.gettempdir()) / "logosp-cache")


def local_copy(path: PathLike) -> Path:
    """A local file with ``path``'s content: ``path`` itself when local, else a copy fetched
    once per node into :func:`cache_dir` (keyed by URI, size and modification time, so a
    replaced object is fetched again; the copy is renamed into place whole, so concurrent
    fetches on one node cannot leave a partial file).

    Raises
    ------
    InputError
        The object does not exist or cannot be read (the cause named).
    """
    if not is_uri(path):
        return Path(path)
    from logosp.utils.atomic import atomic_path

    p = RemotePath(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise InputError(f"{p}: no such object") from None
    tag = hashlib.sha256(f"{p}|{st.st_size}|{st.st_mtime}".encode()).hexdigest()[:16]
    dest = cache_dir() / tag / p.name
    if dest.is_file() and dest.stat().st_size == st.st_size:
        return dest
    with atomic_path(dest) as tmp, p.open("rb") as src, open(tmp, "wb") as out:
        for block in iter(lambda: src.read(8 << 20), b""):
            out.write(block)
    if dest.stat().st_size != st.st_size:
        raise CorruptFileError(f"{p}: fetched {dest.stat().st_size} of {st.st_size} bytes")
    return dest
