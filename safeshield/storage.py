"""Results on disk that survive interruptions: atomic files and run directories committed in one rename.

A run's files are first written into ``runs/.<name>.partial-<pid>/``; its manifest ``run.json`` (the run's
config, its hash and the SHA-256 of every file) is written last; then the directory is renamed to
``runs/<name>/``. A run counts as finished only if its manifest parses, its config hash is the one asked
for, and every file it lists is there with the listed hash. Anything else (a partial directory left by a
killed process, a file truncated or edited, a run of another config) is redone.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["MANIFEST", "atomic_write_bytes", "commit_run", "finished_manifest", "remove_partials", "sha256"]

MANIFEST = "run.json"

_UMASK = os.umask(0)
os.umask(_UMASK)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and one ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(temporary, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give the usual permissions
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def commit_run(runs_dir: Path, name: str, files: dict[str, bytes], manifest: dict) -> Path:
    """Write ``files`` (relative path -> bytes) and the manifest as ``runs_dir/name``, atomically."""
    runs_dir = Path(runs_dir)
    runs_dir.mkdir(parents=True, exist_ok=True)
    staging = runs_dir / f".{name}.partial-{os.getpid()}"
    if staging.exists():
        shutil.rmtree(staging)
    try:
        hashes = {}
        for relative, data in sorted(files.items()):
            target = staging / relative
            if staging.resolve() not in target.resolve().parents:
                raise ValueError(f"run file {relative!r} would be written outside its run directory")
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)
            hashes[relative] = sha256(data)
        manifest = {**manifest, "files": hashes}
        atomic_write_bytes(staging / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())
        final = runs_dir / name
        if final.exists():
            shutil.rmtree(final)
        os.rename(staging, final)
    except BaseException:  # Ctrl-C mid-commit included: leave no staging directory behind
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return final


def finished_manifest(run_dir: Path, config_hash: str | None = None) -> tuple[dict | None, str]:
    """``(manifest, "")`` if ``run_dir`` holds a finished run (of ``config_hash`` if given), else ``(None, why)``."""
    run_dir = Path(run_dir)
    path = run_dir / MANIFEST
    if not path.is_file():
        return None, "no run.json" if run_dir.exists() else "not run yet"
    try:
        manifest = json.loads(path.read_text())
        files = manifest["files"]
    except (ValueError, KeyError, TypeError) as error:
        return None, f"unreadable run.json ({error})"
    if config_hash is not None and manifest.get("config_hash") != config_hash:
        return None, "run.json is of another configuration"
    for relative, digest in files.items():
        file = run_dir / relative
        if not file.is_file():
            return None, f"{relative} is missing"
        if sha256(file.read_bytes()) != digest:
            return None, f"{relative} does not match its recorded hash"
    return manifest, ""


def remove_partials(runs_dir: Path) -> list[Path]:
    """Delete staging directories left by interrupted runs; return what was removed."""
    runs_dir = Path(runs_dir)
    removed = []
    if runs_dir.is_dir():
        for entry in runs_dir.iterdir():
            if entry.is_dir() and entry.name.startswith(".") and ".partial-" in entry.name:
                shutil.rmtree(entry, ignore_errors=True)
                removed.append(entry)
    return removed
