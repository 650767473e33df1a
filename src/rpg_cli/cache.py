"""Content-addressed stage artifacts in a run's work directory.

Every stage writes one ``.npz`` artifact named ``NN_<stage>.<key12>.npz``: ``NN`` is the stage's
position in the pipeline, ``key12`` the first 12 hex digits of its cache key. The key is the SHA-256
of the stage name, the artifact format version, the stage's own parameters, the cache keys of the
artifacts it was computed from and the identity of the model weights it used. Several configurations
can therefore share one work directory: they share every artifact whose key is equal and never
overwrite each other.

An artifact holds its arrays plus a small JSON header (array ``__header__``): stage, format version,
params, input keys, own key, timing and network evaluations. Writes are atomic (temporary file in the
same folder, fsync, rename, fsync of the folder), so a run killed at any moment leaves either the old
state or the complete new artifact, never half a file. A truncated, unreadable or mismatching artifact
is reported and treated as missing.

The work directory is locked with ``fcntl.flock`` for the duration of a run. The lock dies with its
process, so a run killed with SIGKILL never blocks its own resume; a second concurrent run refuses.

Each invocation records its chain of (stage, key, inputs, params) in ``chains/<key12>.json`` and
``last_chain.json``; ``prune`` removes every artifact that no recorded chain uses.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from rpg_cli.errors import CacheLockedError, InputError

FORMAT_VERSION = 1
HEADER_KEY = "__header__"
_NAME_RE = re.compile(r"^(\d\d)_([a-z_]+)\.([0-9a-f]{12})\.npz$")

Warn = Callable[[str], None]
_UMASK = os.umask(0)
os.umask(_UMASK)


def _canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable in a cache key: {type(o).__name__}")


def cache_key(
    stage: str,
    params: Mapping[str, Any],
    input_keys: Mapping[str, str],
    weights: Mapping[str, str] | None = None,
) -> str:
    """SHA-256 hex digest identifying one stage's artifact (stage, version, params, inputs, weights)."""
    payload = {
        "stage": stage,
        "format_version": FORMAT_VERSION,
        "params": dict(params),
        "inputs": dict(input_keys),
        "weights": dict(weights or {}),
    }
    return hashlib.sha256(_canonical_json(payload).encode()).hexdigest()


def file_digest(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-256 of a file's bytes (used for the identity of input images and weight files)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


@dataclass
class Artifact:
    """One stage's output: named arrays plus its header."""

    stage: str
    key: str
    arrays: dict[str, np.ndarray]
    header: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.arrays[name]
        except KeyError:
            raise KeyError(f"artifact {self.stage} has no array {name!r} (has {sorted(self.arrays)})") from None

    def __contains__(self, name: str) -> bool:
        return name in self.arrays


def artifact_filename(index: int, stage: str, key: str) -> str:
    return f"{index:02d}_{stage}.{key[:12]}.npz"


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


FAILPOINT_ENV = "RPG_FAILPOINT"
_failpoint_hits: dict[str, int] = {}


def failpoint(name: str) -> None:
    """Fault injection for the robustness suite (`tests/test_faults.py`, `tools/fault_inject.py`).

    ``$RPG_FAILPOINT`` = ``[kill|int|stop@]PATTERN[#N]``: at the N-th (default first) point whose
    name matches the glob PATTERN, this process sends itself SIGKILL (``kill``, the default), SIGINT
    (``int``) or SIGSTOP (``stop``: the test then acts while the run holds its lock). Points: ``stage:<stage>`` (a stage starts computing), ``progress:<stage>`` (a stage's
    inner loop reports progress), ``write:<file name>`` (half of a file is in its temporary file),
    ``rename:<file name>`` (complete and fsynced, not yet renamed), ``saved:<stage>`` (artifact
    renamed into place). Unset: a dictionary lookup, nothing else.
    """
    spec = os.environ.get(FAILPOINT_ENV)
    if not spec:
        return
    import fnmatch
    import signal

    action, _, rest = spec.rpartition("@")
    pattern, _, nth = rest.partition("#")
    if not fnmatch.fnmatchcase(name, pattern):
        return
    hits = _failpoint_hits[spec] = _failpoint_hits.get(spec, 0) + 1
    if hits == int(nth or 1):
        sig = {"int": signal.SIGINT, "stop": signal.SIGSTOP}.get(action, signal.SIGKILL)
        os.kill(os.getpid(), sig)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` atomically: temp file in the same folder, fsync, rename, fsync folder.

    The temporary file is ``.<name>.<pid>.<random>.tmp``: `remove_dead_temporaries` can tell the
    leftovers of a killed process from a live writer's file.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            half = len(data) // 2
            f.write(data[:half])
            failpoint(f"write:{path.name}")
            f.write(data[half:])
            f.flush()
            os.fsync(f.fileno())
        failpoint(f"rename:{path.name}")
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)


def encode_npz(arrays: Mapping[str, np.ndarray], header: Mapping[str, Any]) -> bytes:
    """Serialise arrays + header to npz bytes, deterministically (fixed zip timestamps, sorted names)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        items = dict(arrays)
        items[HEADER_KEY] = np.frombuffer(_canonical_json(header).encode(), dtype=np.uint8)
        for name in sorted(items):
            arr = np.asarray(items[name])
            if arr.dtype == object:
                raise TypeError(f"artifact array {name!r} has dtype object; store numbers or strings")
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(info, npy.getvalue())
    return buf.getvalue()


def write_artifact(path: Path, arrays: Mapping[str, np.ndarray], header: Mapping[str, Any]) -> None:
    atomic_write_bytes(Path(path), encode_npz(arrays, header))


def read_artifact(path: Path) -> Artifact:
    """Read an artifact file; raises `ValueError` (or OSError) when it is truncated or malformed."""
    path = Path(path)
    if path.is_dir():
        raise ValueError("is a directory, not an artifact file")
    with np.load(path, allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    if HEADER_KEY not in arrays:
        raise ValueError("has no rpg header")
    header = json.loads(arrays.pop(HEADER_KEY).tobytes().decode())
    return Artifact(stage=header.get("stage", "?"), key=header.get("key", ""), arrays=arrays, header=header, path=path)


class WorkDir:
    """A run's work directory: artifacts, recorded chains and the run lock."""

    def __init__(self, path: str | os.PathLike, warn: Warn | None = None):
        self.path = Path(path)
        self.warn: Warn = warn or (lambda msg: None)
        self._lock_fd: int | None = None
        self._created = False

    # -- lifecycle -------------------------------------------------------------------------------
    def create(self) -> "WorkDir":
        if self.path.exists() and not self.path.is_dir():
            raise InputError(f"{self.path}: work directory path exists and is not a directory")
        self._created = not self.path.exists()
        try:
            self.path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"{self.path}: cannot create the work directory ({e.strerror or e})") from None
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise InputError(f"{self.path}: work directory is not writable")
        return self

    def lock(self) -> None:
        """Take the exclusive run lock, or raise `CacheLockedError` if another process holds it."""
        lock_path = self.path / ".lock"
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise InputError(f"{lock_path}: cannot open the work-directory lock ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                raise CacheLockedError(
                    f"{self.path}: another rpg run is using this work directory; wait for it or pass another --work-dir"
                ) from None
            raise
        self._lock_fd = fd

    def unlock(self) -> None:
        if self._lock_fd is not None:
            try:
                fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            finally:
                os.close(self._lock_fd)
                self._lock_fd = None

    def __enter__(self) -> "WorkDir":
        self.create()
        self.lock()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.unlock()
        self._remove_if_unused()

    def _remove_if_unused(self) -> None:
        """A work directory this run created and left without any artifact (e.g. the first stage refused
        a bad image) is removed again, so a failed run leaves nothing behind."""
        if not self._created:
            return
        try:
            entries = {p.name for p in self.path.iterdir()}
            if entries <= {".lock"}:
                (self.path / ".lock").unlink(missing_ok=True)
                self.path.rmdir()
        except OSError:  # someone else started using it meanwhile: leave it
            pass

    # -- artifacts -------------------------------------------------------------------------------
    def artifact_path(self, index: int, stage: str, key: str) -> Path:
        return self.path / artifact_filename(index, stage, key)

    def load(self, index: int, stage: str, key: str) -> Artifact | None:
        """The artifact with this key, or None when missing or unusable (then a warning is emitted)."""
        path = self.artifact_path(index, stage, key)
        if not path.exists() and not path.is_symlink():
            return None
        try:
            art = read_artifact(path)
        except Exception as e:  # noqa: BLE001 - any unreadable artifact is recomputed
            self.warn(f"{path.name}: unreadable artifact ({_short(e)}); recomputing {stage}")
            self._discard(path)
            return None
        problem = None
        if art.header.get("format_version") != FORMAT_VERSION:
            problem = f"format version {art.header.get('format_version')!r}, expected {FORMAT_VERSION}"
        elif art.header.get("stage") != stage:
            problem = f"header says stage {art.header.get('stage')!r}, expected {stage!r}"
        elif art.header.get("key") != key:
            problem = "header key does not match its file name"
        if problem:
            self.warn(f"{path.name}: {problem}; recomputing {stage}")
            self._discard(path)
            return None
        return art

    def _discard(self, path: Path) -> None:
        """Move a bad artifact out of the way so the recomputed one can take its name."""
        try:
            if path.is_dir() and not path.is_symlink():
                bad = path.with_name(path.name + ".bad")
                if bad.exists():
                    return
                os.replace(path, bad)
            else:
                path.unlink()
        except OSError:
            pass

    def save(
        self,
        index: int,
        stage: str,
        key: str,
        arrays: Mapping[str, np.ndarray],
        header: Mapping[str, Any],
    ) -> Artifact:
        path = self.artifact_path(index, stage, key)
        full_header = dict(header)
        full_header.update(stage=stage, key=key, format_version=FORMAT_VERSION)
        if path.is_dir() and not path.is_symlink():
            self._discard(path)
        try:
            write_artifact(path, arrays, full_header)
        except OSError as e:
            raise InputError(f"{path}: cannot write the {stage} artifact ({e.strerror or e})") from None
        return Artifact(stage=stage, key=key, arrays=dict(arrays), header=full_header, path=path)

    def artifacts(self) -> list[Path]:
        return sorted(p for p in self.path.glob("*.npz") if _NAME_RE.match(p.name))

    # -- chains ----------------------------------------------------------------------------------
    def record_chain(self, chain: list[dict[str, Any]], extra: Mapping[str, Any] | None = None) -> None:
        """Record an invocation's chain (list of {stage, index, key, inputs, params, ...})."""
        doc = {"chain": chain, **(dict(extra) if extra else {})}
        data = json.dumps(doc, indent=1, sort_keys=True, default=_json_default).encode()
        chains = self.path / "chains"
        last_key = chain[-1]["key"] if chain else "empty"
        target = chains / f"{last_key[:12]}.json"
        try:
            chains.mkdir(exist_ok=True)
            atomic_write_bytes(target, data)
            target = self.path / "last_chain.json"
            atomic_write_bytes(target, data)
        except OSError as e:
            raise InputError(f"{target}: cannot record the run ({e.strerror or e})") from None

    def last_chain(self) -> dict[str, Any] | None:
        return _read_json(self.path / "last_chain.json", self.warn)

    def recorded_chains(self) -> list[dict[str, Any]]:
        out = []
        for p in sorted((self.path / "chains").glob("*.json")):
            doc = _read_json(p, self.warn)
            if doc is not None:
                out.append(doc)
        last = self.last_chain()
        if last is not None:
            out.append(last)
        return out

    def status(self) -> list[dict[str, Any]]:
        """Each stage of the last recorded chain: done / stale / missing, with key and timing.

        Stale: the artifact exists but the input keys it records differ from the current keys of the
        artifacts the chain computes it from (an upstream artifact was recomputed differently).
        """
        doc = self.last_chain()
        if doc is None:
            raise InputError(f"{self.path}: not an rpg work directory (no last_chain.json); run `rpg reconstruct` first")
        current: dict[str, str] = {}
        rows = []
        for entry in doc["chain"]:
            stage, key, index = entry["stage"], entry["key"], int(entry["index"])
            row = {"stage": stage, "key": key[:12], "seconds": entry.get("seconds"), "cached": entry.get("cached")}
            path = self.artifact_path(index, stage, key)
            art = None
            if path.is_file():
                try:
                    art = read_artifact(path)
                except Exception:  # noqa: BLE001
                    art = None
            if art is None:
                row["state"] = "missing"
            else:
                recorded_inputs = art.header.get("inputs", {})
                expected = {name: current.get(name, k) for name, k in entry.get("inputs", {}).items()}
                row["state"] = "done" if recorded_inputs == expected else "stale"
            # what downstream stages should see as this stage's key
            current[stage] = key
            rows.append(row)
        return rows

    def prune(self) -> list[Path]:
        """Remove every artifact (and stray temp file) that no recorded chain uses. Returns removed paths."""
        used = set()
        for doc in self.recorded_chains():
            for e in doc.get("chain", []):
                used.add(artifact_filename(int(e["index"]), e["stage"], e["key"]))
        removed = []
        for p in list(self.artifacts()) + list(self.path.glob(".*.tmp")) + list(self.path.glob("*.npz.bad")):
            if p.name not in used:
                try:
                    if p.is_dir():
                        import shutil

                        shutil.rmtree(p)
                    else:
                        p.unlink()
                    removed.append(p)
                except OSError:
                    pass
        return removed


def _read_json(path: Path, warn: Warn) -> dict[str, Any] | None:
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        warn(f"{path.name}: unreadable ({_short(e)}); ignored")
        return None


def _short(e: BaseException) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())[:200]


def remove_dead_temporaries(target: Path) -> None:
    """Delete ``.<target name>.<pid>.*.tmp`` beside `target` left by writers that no longer run
    (a run killed while writing its output mesh); a live process's temporary file is kept."""
    target = Path(target)
    for p in target.parent.glob(f".{glob_escape(target.name)}.*.tmp"):
        pid = p.name[len(target.name) + 2 :].split(".", 1)[0]
        if not pid.isdigit() or _pid_alive(int(pid)):
            continue
        try:
            p.unlink()
        except OSError:
            pass


def glob_escape(name: str) -> str:
    import glob

    return glob.escape(name)


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(workdir: Path, names: Iterable[str] = ()) -> None:
    """Delete leftover ``.*.tmp`` files from a killed run (only safe while holding the lock)."""
    for p in Path(workdir).glob(".*.tmp"):
        try:
            p.unlink()
        except OSError:
            pass
