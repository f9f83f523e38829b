"""Weight files: found in a local folder first, else downloaded to a cache, always hash-checked."""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from app.errors import UserError

#: Environment variable naming a local folder of weight files (checked before any download).
WEIGHTS_DIR_ENV = "SIMPLACE_WEIGHTS_DIR"
#: Environment variable naming the download cache (default ~/.cache/simplace/weights).
CACHE_DIR_ENV = "SIMPLACE_CACHE_DIR"
DOWNLOAD_TIMEOUT_S = 60.0


class WeightsError(UserError, RuntimeError):
    """A weight file is missing, unreadable, or does not match its pinned hash."""

    code = "weights_error"


@dataclass(frozen=True)
class WeightsFile:
    """A published weight file: where it came from and what it must hash to."""

    filename: str
    url: str
    sha256: str | None  # None: not pinned (only a local copy is accepted, never a download)
    size_bytes: int | None = None


def sha256_of(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def default_cache_dir() -> Path:
    env = os.environ.get(CACHE_DIR_ENV)
    return Path(env) if env else Path.home() / ".cache" / "simplace" / "weights"


def _check(path: Path, wf: WeightsFile) -> Path:
    if wf.sha256 is None:
        return path
    got = sha256_of(path)
    if got != wf.sha256:
        raise WeightsError(
            f"{path} has sha256 {got}, expected {wf.sha256} for {wf.filename} ({wf.url}); "
            "the file is corrupt or a different release: delete it and fetch it again"
        )
    return path


def _remember(local: Path, cached: Path) -> None:
    """Link a verified local weight file into the cache (no copy), so that a later call without the local
    folder (the CLI after the server's set-up, say) finds it offline. Best effort: a read-only cache is fine."""
    if cached.exists() or cached.is_symlink():
        return
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        cached.symlink_to(local.resolve())
    except OSError:
        pass


def resolve(wf: WeightsFile, weights_dir: Path | str | None = None, download: bool = True) -> Path:
    """Return a verified local path for ``wf``.

    Order: ``weights_dir`` (or ``$SIMPLACE_WEIGHTS_DIR``), then the cache, then a download from
    ``wf.url`` into the cache (atomically: a partial download never looks like a finished one). A file
    found in the local folder is linked into the cache, so later calls find it without the folder.
    """
    folder = weights_dir if weights_dir is not None else os.environ.get(WEIGHTS_DIR_ENV)
    searched: list[str] = []
    cache = default_cache_dir()
    if folder:
        local = Path(folder) / wf.filename
        searched.append(str(local))
        if local.is_file():
            _check(local, wf)
            if wf.sha256 is not None:  # only a file whose hash is pinned stands in for the download
                _remember(local, cache / wf.filename)
            return local
    cached = cache / wf.filename
    searched.append(str(cached))
    if cached.is_file():
        return _check(cached, wf)
    if wf.sha256 is None:
        raise WeightsError(
            f"{wf.filename} was not found (looked in: {', '.join(searched)}) and has no pinned sha256, "
            f"so it is not downloaded; fetch it from {wf.url} and put it in ${WEIGHTS_DIR_ENV}"
        )
    if not download:
        raise WeightsError(f"{wf.filename} was not found (looked in: {', '.join(searched)}) and downloads are off")
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=cache, prefix=f".{wf.filename}.", suffix=".part")
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(wf.url, timeout=DOWNLOAD_TIMEOUT_S) as resp:
            shutil.copyfileobj(resp, out)
        _check(tmp, wf)
        tmp.replace(cached)
    except WeightsError:
        tmp.unlink(missing_ok=True)
        raise
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WeightsError(
            f"{wf.filename} was not found locally (looked in: {', '.join(searched)}) and downloading "
            f"{wf.url} failed: {e}. Put the file in ${WEIGHTS_DIR_ENV} to work offline."
        ) from e
    return cached
