"""A versioned index's versions: CURRENT, numbering, lineage, deriving a version from another, pruning."""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.store.failpoints import failpoint
from app.store.format import (
    CHANGES,
    CURRENT,
    MANIFEST,
    PARTIAL_SUFFIX,
    VERSIONS,
    StoreError,
    current_version,
    fsync_dir,
    is_versioned,
    read_manifest,
    sha256_file,
    version_dir,
    write_json_atomic,
)
from app.store.locks import served_versions, writer_lock

#: How many versions ``index build|add|remove|calibrate`` keep (newest first; 0: all); SIMPLACE_INDEX_KEEP_VERSIONS.
DEFAULT_KEEP_VERSIONS = 5


def version_numbers(root: Path | str) -> list[int]:
    """The finished versions of a versioned index, oldest first."""
    folder = Path(root) / VERSIONS
    if not folder.is_dir():
        return []
    return sorted(int(d.name) for d in folder.iterdir() if d.name.isdigit() and (d / MANIFEST).is_file())


def next_version_dir(root: Path | str) -> Path:
    """Where the next version is written (its ``.partial`` sibling is resumed if a run was interrupted)."""
    return version_dir(root, max(version_numbers(root), default=0) + 1)


def set_current(root: Path | str, number: int) -> None:
    """Point CURRENT at version ``number`` in one rename (a server's reload sees the old or the new, never half),
    under the writer lock, checked to be still this process's just before."""
    root = Path(root)
    with writer_lock(root, "switch") as lock:
        if number not in version_numbers(root):
            have = ", ".join(map(str, version_numbers(root))) or "none"
            raise StoreError(f"{root} has no version {number}; it has: {have}")
        failpoint("publication")
        tmp = root / f".{CURRENT}.tmp"
        with tmp.open("w") as f:
            f.write(f"{number}\n")
            f.flush()
            os.fsync(f.fileno())
        lock.check()
        tmp.replace(root / CURRENT)
        fsync_dir(root)
        failpoint("current")


def version_changes(folder: Path | str) -> dict[str, list[str]] | None:
    """The names a version folder's change added and removed (``CHANGES``), or None where it keeps none (a build,
    a version from before changes were kept) or the file cannot be read."""
    try:
        changes = json.loads((Path(folder) / CHANGES).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return changes if isinstance(changes, dict) else None


def unswitched_version(root: Path | str, origin: dict[str, Any], changes: dict[str, list[str]]) -> int | None:
    """A finished version newer than CURRENT that made exactly this change (``origin``: its ``lineage`` record,
    ``changes``: the names added and removed) from the current version: what a run leaves when it is stopped
    between its version's final rename and the switch. Running the same change again switches to it."""
    root = Path(root)
    current = current_version(root)
    for n in reversed(version_numbers(root)):
        if n <= current:
            break
        folder = version_dir(root, n)
        try:
            made = json.loads((folder / MANIFEST).read_text()).get("version", {})
        except (OSError, json.JSONDecodeError):
            continue
        if {k: made.get(k) for k in origin} == origin and version_changes(folder) == changes:
            return n
    return None


def version_summary(root: Path | str) -> list[dict[str, Any]]:
    """Each version's number, creation time, parent, operation, counts and whether it is current or served."""
    root = Path(root)
    current = current_version(root) if is_versioned(root) else None
    served = served_versions(root)
    out = []
    for n in version_numbers(root):
        m = json.loads((version_dir(root, n) / MANIFEST).read_text())
        v = m.get("version", {})
        out.append({
            "version": n, "created": m.get("created"), "parent": v.get("parent"), "operation": v.get("operation"),
            "added": v.get("added", 0), "removed": v.get("removed", 0), "references": m["counts"]["references"],
            "current": n == current, "served_by": served.get(n, 0),
        })  # fmt: skip
    return out


def keep_versions_setting(given: int | None = None) -> int:
    """``given``, else $SIMPLACE_INDEX_KEEP_VERSIONS, else DEFAULT_KEEP_VERSIONS."""
    if given is not None:
        return given
    raw = os.environ.get("SIMPLACE_INDEX_KEEP_VERSIONS", "")
    try:
        return int(raw) if raw.strip() else DEFAULT_KEEP_VERSIONS
    except ValueError:
        raise StoreError(f"SIMPLACE_INDEX_KEEP_VERSIONS must be a whole number, got {raw!r}") from None


def prune_versions(root: Path | str, keep: int | None = None) -> list[int]:
    """Delete all but the newest ``keep`` versions (0: none deleted; None: the setting); never the current
    one or one a server holds a lease on. Returns the numbers deleted."""
    keep = keep_versions_setting(keep)
    if keep < 0:
        raise StoreError(f"keep must be 0 (all) or more, got {keep}")
    root = Path(root)
    with writer_lock(root, "prune"):
        numbers = version_numbers(root)
        if keep == 0 or len(numbers) <= keep:
            return []
        protected = set(numbers[-keep:]) | {current_version(root)} | set(served_versions(root))
        gone = [n for n in numbers if n not in protected]
        for n in gone:
            folder = version_dir(root, n)
            trash = folder.with_name(f".{n}.deleting")  # renamed first: a reader never sees half a version
            folder.replace(trash)
            shutil.rmtree(trash, ignore_errors=True)
        return gone


def derive_version(
    root: Path | str,
    replace: dict[str, NDArray[Any] | None],
    manifest_changes: dict[str, Any],
    operation: str,
    drop_manifest_keys: Sequence[str] = (),
) -> Path:
    """A new version from the current one: every file hard-linked (copied where links fail) except those in
    ``replace`` (written anew, or left out for None), the manifest updated; then CURRENT points at it."""
    root = Path(root)
    with writer_lock(root, operation):
        parent_no = current_version(root)
        parent = version_dir(root, parent_no)
        m = read_manifest(parent)
        out = next_version_dir(root)
        tmp = out.with_name(out.name + PARTIAL_SUFFIX)
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        files = dict(m["files"])
        for name in m["files"]:
            if name in replace or name == CHANGES:
                files.pop(name)
                continue
            try:
                os.link(parent / name, tmp / name)
            except OSError:
                shutil.copy2(parent / name, tmp / name)
        for name, values in replace.items():
            if values is None:
                continue
            with (tmp / name).open("wb") as f:
                np.save(f, np.ascontiguousarray(values), allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            files[name] = sha256_file(tmp / name)
        manifest = {k: v for k, v in m.items() if k not in drop_manifest_keys}
        manifest.update(manifest_changes)
        manifest["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        manifest["version"] = {"number": int(out.name), **lineage(parent_no, sha256_file(parent / MANIFEST), operation)}
        manifest["files"] = files
        write_json_atomic(tmp / MANIFEST, manifest)
        fsync_dir(tmp)
        failpoint("files")
        tmp.replace(out)
        set_current(root, int(out.name))
        return out


def lineage(parent: int | None, parent_manifest_sha256: str, operation: str, added: int = 0, removed: int = 0,
            **what: Any) -> dict[str, Any]:  # fmt: skip
    """The manifest's ``version`` record (less its number): the parent, its manifest's sha256 and what changed."""
    return {"parent": parent, "parent_manifest_sha256": parent_manifest_sha256, "operation": operation,
            "added": added, "removed": removed, **what}  # fmt: skip
