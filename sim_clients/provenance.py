"""Where a kept result came from (every ``results.json`` of docs/results carries it): the commit
of the checkout a run began on and the sha256 of its inputs. No heavy imports: LIBERO's
environment writes it too."""

from __future__ import annotations

from pathlib import Path


def sha256(path: Path) -> str:
    """The sha256 of a file, or of a folder's files (their relative paths and contents, sorted)."""
    import hashlib

    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if path.is_dir():
            h.update(str(f.relative_to(path)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def provenance(**inputs: Path | None) -> dict:
    """Where a result came from: the commit of this checkout (with ``+dirty`` where it has
    changes) and the sha256 of each input file or folder given."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, check=True).stdout.strip()
        commit += "+dirty" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        commit = None
    return {"commit": commit, **{f"{k}_sha256": sha256(Path(v)) for k, v in inputs.items()
                                 if v is not None and Path(v).exists()}}
