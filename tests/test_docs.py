"""The product stands alone: no file of the repository points outside it, and every relative
link of its documentation resolves to a file inside it."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TEXT = {".md", ".py", ".toml", ".cfg", ".txt", ".yml", ".yaml", ".sh", ".json", ""}
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
SHARED = "/".join(("..", "shared"))  # the team's folder beside the repository, spelled so that this file names no path
OUTSIDE = re.compile("|".join(re.escape(p) for p in (SHARED, "/work/", "../../")))
SELF = Path(__file__).resolve()


def _files():
    """The repository's files (tracked and not ignored), text ones, this test aside."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                            capture_output=True, text=True, check=True).stdout.split("\n")
    for name in filter(None, listed):
        path = ROOT / name
        if path == SELF or not path.is_file() or path.stat().st_size > 2_000_000:
            continue
        if path.suffix in TEXT or path.name in ("Makefile", "Dockerfile"):
            yield path


def test_no_file_points_outside_the_repository():
    offenders = []
    for path in _files():
        for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if OUTSIDE.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not offenders, "\n".join(offenders)


def test_every_relative_link_of_the_docs_resolves_inside_the_repository():
    broken = []
    for path in _files():
        if path.suffix != ".md":
            continue
        for target in LINK.findall(path.read_text()):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue  # a URL or an anchor of the same page
            resolved = (path.parent / target.split("#")[0]).resolve()
            if not resolved.is_relative_to(ROOT) or not resolved.exists():
                broken.append(f"{path.relative_to(ROOT)}: {target}")
    assert not broken, "\n".join(broken)


def test_the_checks_catch_what_they_look_for():
    assert OUTSIDE.search(f"see {SHARED}/design/mechanisms.md")
    assert LINK.findall("the [schema](docs/side-channel.md#keys) and [paper](https://arxiv.org)") == [
        "docs/side-channel.md#keys", "https://arxiv.org"]


def test_the_statistics_file_is_documented_field_by_field():
    """docs/statistics.md names every key the loader reads, so that a user can write or check a
    file from the repository alone."""
    from dataclasses import fields

    from stats import schema
    from stats.constants import MiningConfig

    doc = (ROOT / "docs" / "statistics.md").read_text()
    records = (MiningConfig, schema.Globals, schema.TypeStats, schema.Shape, schema.SliceStats, schema.ClassStats,
               schema.Profile, schema.SceneStats, schema.SceneTask, schema.SceneClause)
    missing = [f"{r.__name__}.{f.metadata.get('key', f.name)}" for r in records for f in fields(r)
               if f"`{f.metadata.get('key', f.name)}`" not in doc]
    assert not missing


def test_every_kept_result_says_where_it_came_from():
    """Every results file of docs/results records its provenance: the commit it began on, or,
    for a run older than provenance, the commit that added it; a hash it gives of an input the
    tree holds is that input's hash now."""
    import gzip
    import json

    from sim_clients.provenance import sha256

    results = sorted((ROOT / "docs" / "results").rglob("results.json*"))
    assert results
    for path in results:
        data = json.loads((gzip.open(path) if path.suffix == ".gz" else path.open()).read())
        prov = data.get("provenance")
        assert prov, f"{path.relative_to(ROOT)} has no provenance"
        assert prov.get("commit") or (prov.get("backfilled") and prov.get("added_in")), path
        shipped = data["config"].get("checkpoint")
        if prov.get("checkpoint_sha256") and shipped and shipped.startswith("docs/"):
            assert prov["checkpoint_sha256"] == sha256(ROOT / shipped), path


def test_the_results_tree_stays_small():
    """Superseded runs leave docs/results (git history keeps them): it stays under 15 MB."""
    size = sum(p.stat().st_size for p in (ROOT / "docs" / "results").rglob("*") if p.is_file())
    assert size < 15 * 2**20, f"docs/results holds {size / 2**20:.1f} MB"
