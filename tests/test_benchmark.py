"""The paired benchmark: its statistics against known values, and a tiny end-to-end run."""

from __future__ import annotations

import json

import pytest

from sim_clients.backbones.vinn import VinnIndex, demo_frames
from sim_clients.benchmark import report
from sim_clients.benchmark.run import BenchConfig, run
from sim_clients.benchmark.stats_tests import mcnemar, wilson
from sim_clients.record import demonstrations, write
from sim_clients.tasks import TRAIN
from stats.mine import mine
from stats.readers import read


def test_wilson_and_mcnemar_match_known_values():
    p, h = wilson(45, 50)
    z, n = 1.959964, 50  # the Wilson half-width by its formula
    expected = z / (1 + z * z / n) * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5)
    assert p == 0.9 and h == pytest.approx(expected, abs=1e-6)
    assert wilson(0, 0) == (0.0, 0.0)
    assert mcnemar(10, 0) == pytest.approx(2 * 0.5 ** 10)
    assert mcnemar(5, 5) == 1.0 and mcnemar(0, 0) == 1.0


def test_a_tiny_paired_run_writes_results_and_the_report(tmp_path):
    tasks = [TRAIN["object_soup_basket"], TRAIN["object_milk_basket"]]
    demos = list(demonstrations(tasks, 2, images=True))
    index = VinnIndex.from_frames(demo_frames(demos), horizon=16)
    index.save(tmp_path / "vinn.npz")
    write(tmp_path / "demos.hdf5", demos)
    (tmp_path / "stats.json").write_text(json.dumps(mine(read(tmp_path / "demos.hdf5"))))
    cfg = BenchConfig(tmp_path / "vinn.npz", tmp_path / "stats.json", cells="O7,D1", trials=2,
                      methods=("bare", "reguide", "reguide:A2"), workers=2, out=tmp_path / "out", max_steps=40)
    results = run(cfg)
    for m in cfg.methods:
        for cell in ("O7", "D1"):
            eps = results["methods"][m][cell]["episodes"]
            assert [e["trial"] for e in eps] == [0, 1] and all(e["steps"] <= 40 for e in eps)
    assert all(e["transports"] == 0 for e in results["methods"]["bare"]["O7"]["episodes"])
    path = report.write(results, cfg.out)
    text = path.read_text()
    assert "Success per axis" in text and "McNemar" in text and "| reguide:A2 |" in text
    assert all((cfg.out / f).stat().st_size > 5000 for f in ("cells.png", "raster.png", "lengths.png"))
