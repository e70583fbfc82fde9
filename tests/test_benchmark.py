"""The paired benchmark: its statistics against known values, and a tiny end-to-end run."""

from __future__ import annotations

import json

import pytest

from sim_clients.backbones.vinn import VinnIndex, demo_frames
from sim_clients.benchmark import report
from sim_clients.benchmark.run import BenchConfig, perception, run
from sim_clients.benchmark.stats_tests import mcnemar, paired_bootstrap, wilson
from sim_clients.cli import main as sim_main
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


def test_the_paired_bootstrap_of_a_difference_of_axis_means():
    """Every pair won by b: +1 with a degenerate interval; on two axes the point estimate is the
    mean of the axes' differences, and the interval holds it and stays inside [-1, 1]."""
    assert paired_bootstrap({"A": [(False, True)] * 10}) == (1.0, 1.0, 1.0)
    pairs = {"A": [(True, True)] * 8 + [(True, False)] * 2, "B": [(False, True)] * 6 + [(False, False)] * 4}
    d, lo, hi = paired_bootstrap(pairs, seed=1)
    assert d == pytest.approx((-0.2 + 0.6) / 2) and -1 <= lo < d < hi <= 1
    assert paired_bootstrap(pairs, seed=1) == (d, lo, hi)   # seeded: the report is reproducible


def test_perception_methods_name_their_detector():
    assert perception("reguide:perception") == "perception:geometric"
    assert perception("reguide:perception=oracle-seg") == "perception:oracle-seg"
    assert perception("reguide:perception=owlv2:/ckpt") == "perception:owlv2:/ckpt"
    assert perception("reguide") is None and perception("reguide:A1") is None
    with pytest.raises(ValueError, match="the detector is one of"):
        perception("reguide:perception=yolo")
    from sim_clients.episode import grounding_source

    assert [grounding_source(g) for g in (True, False, "perception", "perception:oracle-seg")] == [
        "oracle", "none", "perception:geometric", "perception:oracle-seg"]
    with pytest.raises(ValueError, match="choose oracle, none or perception:SPEC"):
        grounding_source("detector:geometric")


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """A VINN index and statistics from two demonstrations of two basket tasks."""
    path = tmp_path_factory.mktemp("assets")
    demos = list(demonstrations([TRAIN["object_soup_basket"], TRAIN["object_milk_basket"]], 2, images=True))
    VinnIndex.from_frames(demo_frames(demos), horizon=16).save(path / "vinn.npz")
    write(path / "demos.hdf5", demos)
    (path / "stats.json").write_text(json.dumps(mine(read(path / "demos.hdf5"))))
    return path


def test_a_tiny_paired_run_writes_results_and_the_report(tmp_path, assets):
    cfg = BenchConfig(
        checkpoint=assets / "vinn.npz",
        stats=assets / "stats.json",
        cells="O7,D1",
        trials=2,
        methods=("bare", "reguide", "reguide:A2", "reguide:replace=hold", "reguide:perception"),
        workers=2,
        out=tmp_path / "out",
        max_steps=40,
    )
    results = run(cfg)
    for m in cfg.methods:
        for cell in ("O7", "D1"):
            eps = results["methods"][m][cell]["episodes"]
            assert [e["trial"] for e in eps] == [0, 1] and all(e["steps"] <= 40 for e in eps)
    assert all(e["transports"] == 0 for e in results["methods"]["bare"]["O7"]["episodes"])
    path = report.write(results, cfg.out)
    text = path.read_text()
    assert "Success per axis" in text and "McNemar" in text and "| reguide:A2 |" in text
    assert "Outcomes by first hand-back" in text and "| reguide:replace=hold |" in text
    assert "Grounding: oracle against perception" in text and "| perception |" in text
    d1 = results["methods"]["reguide"]["D1"]["episodes"]     # the per-cell interventions, in trial order
    assert f"| D1 | reguide | {d1[0]['transports']}, {d1[1]['transports']} |" in text
    assert all(e["grounding"] == "perception:geometric" and e["estimate_errors_m"]
               for c in results["methods"]["reguide:perception"].values() for e in c["episodes"])
    for e in (e for c in results["methods"]["reguide:replace=hold"].values() for e in c["episodes"]):
        assert e["first_hand_back"] is not None or e["replaced_replans"] == 0  # nothing replaced before a hand-back
    assert all((cfg.out / f).stat().st_size > 5000 for f in ("cells.png", "raster.png", "lengths.png"))


def test_episodes_on_a_local_ray_instance_match_the_worker_pool(tmp_path, assets):
    """--ray local: the same episodes as Ray tasks give the same records as the process pool
    (episodes are deterministic: stored initial states, a deterministic backbone)."""
    pytest.importorskip("ray")
    kw = dict(cells="O7", trials=2, methods=("bare", "reguide"), workers=2, max_steps=30)
    pool = run(BenchConfig(checkpoint=assets / "vinn.npz", stats=assets / "stats.json", out=tmp_path / "pool", **kw))
    on_ray = run(BenchConfig(checkpoint=assets / "vinn.npz", stats=assets / "stats.json", out=tmp_path / "ray",
                             ray="local", **kw))
    keys = ("trial", "success", "steps", "transports", "timeline")
    for m in kw["methods"]:
        a, b = pool["methods"][m]["O7"]["episodes"], on_ray["methods"][m]["O7"]["episodes"]
        assert [[e[k] for k in keys] for e in a] == [[e[k] for k in keys] for e in b]
    assert (tmp_path / "ray" / "results.json").exists()


def test_resume_keeps_the_logged_episodes_and_runs_the_rest(tmp_path, assets):
    """An interrupted run (its log cut after two episodes, the third torn) resumes to the
    same records as an uninterrupted one; another configuration in the same folder is refused."""
    kw = dict(cells="O7", trials=2, methods=("bare", "reguide"), workers=2, max_steps=20, out=tmp_path / "b")
    whole = run(BenchConfig(checkpoint=assets / "vinn.npz", stats=assets / "stats.json", **kw))
    log = tmp_path / "b" / "episodes.jsonl"
    lines = log.read_text().splitlines()
    assert len(lines) == 1 + 4 and "config" in json.loads(lines[0])
    log.write_text("\n".join(lines[:3]) + "\n" + lines[3][:25])  # header, two episodes, a torn one
    resumed = run(BenchConfig(checkpoint=assets / "vinn.npz", stats=assets / "stats.json", resume=True, **kw))
    assert resumed["resumed"] == 2 and len(log.read_text().splitlines()) == 5
    keys = ("trial", "success", "steps", "transports")
    for m in kw["methods"]:
        a, b = whole["methods"][m]["O7"]["episodes"], resumed["methods"][m]["O7"]["episodes"]
        assert [[e[k] for k in keys] for e in a] == [[e[k] for k in keys] for e in b]
    with pytest.raises(ValueError, match="chunk"):
        run(BenchConfig(checkpoint=assets / "vinn.npz", stats=assets / "stats.json", resume=True, chunk=8, **kw))


def _results(folder, outcomes):
    """A results.json of method 'reguide' on cell A1 with the given (success, steps) per trial."""
    folder.mkdir()
    episodes = [{"trial": t, "success": s, "steps": n, "transports": 1, "causes": {"S4": 1}}
                for t, (s, n) in enumerate(outcomes)]
    (folder / "results.json").write_text(json.dumps({"methods": {"reguide": {"A1": {"episodes": episodes}}}}))
    return folder


def test_compare_pairs_episodes_by_method_cell_and_trial(tmp_path, capsys):
    a = _results(tmp_path / "a", [(True, 60), (False, 520), (True, 80)])
    b = _results(tmp_path / "b", [(True, 60), (True, 300), (True, 81)])
    assert sim_main(["compare", str(a), str(b), "-o", str(tmp_path / "c.md")]) == 0
    shown = capsys.readouterr().out
    assert "| reguide | 3 | 2 | 3 | 2 | 1 | 3 | 3 | 1 | 0 |" in shown
    assert "A1 trial 1: success False -> True; steps 520 -> 300" in shown and "A1 trial 2: steps 80 -> 81" in shown
    assert (tmp_path / "c.md").read_text() == shown
    assert sim_main(["compare", str(a), str(tmp_path / "none")]) == 1
    assert "no such file" in capsys.readouterr().err


def test_the_report_says_where_the_failed_grasps_closed():
    """The close-site table counts, over the compositional episodes that failed at the grasp,
    the last close of each: never, over the object in the air, beside it, at it."""
    def ep(stage, closes):
        return {"success": stage is None, "failure_stage": stage, "closes": closes}

    episodes = [ep("grasp", []), ep("grasp", [[40, -0.01, 0.0], [90, 0.005, 0.0]]), ep("grasp", [[50, -0.02, 0.05]]),
                ep("grasp", [[60, -0.01, 0.01]]), ep(None, [[30, 0.0, 0.0]]), ep("carry", [[30, 0.0, 0.0]])]
    methods = {"reguide": {"B1": {"axis": "Target Object", "episodes": episodes},
                           "O1": {"axis": "Orig", "episodes": [ep("grasp", [])] * 3}}}
    text = "\n".join(report._close_table(methods))
    assert "| never closed | over it, in the air | beside it | at it |" in text
    assert "| reguide | 4 | 1 | 1 | 1 | 1 | -1.0 |" in text   # the last closes: 0.5, -2, -1 cm over the top
    push = {"reguide": {"A5": {"axis": "Target Region", "episodes": [{"success": False, "failure_stage": "grasp"}]}}}
    assert report._close_table(push) == []   # push episodes record no closes


def test_the_report_pairs_every_other_guided_method_against_the_papers():
    """Two cells, the paper's method against a beyond-paper one, trial by trial: the compositional
    pairs the other wins and loses, McNemar's exact p over them, and Orig counted apart."""
    def cell(axis, outcomes):
        return {"axis": axis, "episodes": [{"success": s} for s in outcomes]}

    methods = {"reguide": {"A1": cell("Target Region", [0, 0, 0, 1, 1]), "O1": cell("Orig", [1, 1])},
               "reguide:X1": {"A1": cell("Target Region", [1, 1, 1, 1, 0]), "O1": cell("Orig", [1, 0])},
               "reguide:perception": {"A1": cell("Target Region", [1] * 5), "O1": cell("Orig", [1, 1])}}
    text = "\n".join(report._paired_table(methods, ["A1", "O1"], "Orig", ("Target Region",)))
    assert "| reguide:X1 | +40.0 |" in text and "| 3 / 1 | 0.62 | 0 / 1 |" in text
    assert "reguide:perception" not in text   # grounding methods have their own table
    assert report._paired_table({"reguide:X1": methods["reguide:X1"]}, ["A1"], "Orig") == []


def test_compare_reads_a_run_kept_compressed(tmp_path):
    """docs/results keeps a large run's results.json gzipped: compare reads it the same."""
    import gzip

    from sim_clients.benchmark.compare import compare

    _results(tmp_path / "a", [(True, 100), (False, 520)])
    _results(tmp_path / "b", [(True, 100), (True, 300)])
    packed = tmp_path / "b" / "results.json.gz"
    packed.write_bytes(gzip.compress((tmp_path / "b" / "results.json").read_bytes()))
    (tmp_path / "b" / "results.json").unlink()
    assert compare(tmp_path / "a", tmp_path / "b")["methods"]["reguide"]["wins"] == 1


def test_the_libero_derived_check_report_pairs_each_episode_and_can_fail_its_targets(tmp_path):
    """`sim_clients.libero.derived_report`: the oracle and the derived episode of each stored state
    paired; a habitual episode the oracle moved and the derivation did not is a miss, an instructed
    one the derivation moved alone a false transport; the registration error is the derived first
    registration against the client's boxes."""
    import json

    from sim_clients.libero.derived_report import report

    def rec(method, cell, trial, transports, derived=None):
        return {"method": method, "cell": cell, "trial": trial, "transports": transports, "success": True,
                "derived": derived, "derived_cause": None if derived else "the prompt does not parse",
                "referents": [[["bowl_1", 0.10, 0.00], ["plate_1", 0.0, 0.20]]]}

    for folder, rows in {"habitual": [rec("reguide", "A1", 0, 1), rec("reguide:zero", "A1", 0, 0),
                                      rec("reguide", "A1", 1, 1),
                                      rec("reguide:zero", "A1", 1, 2, "bowl_1@0.130,0.040->plate_1@0.000,0.200")],
                         "instructed": [rec("reguide", "B1", 0, 0), rec("reguide:zero", "B1", 0, 1,
                                                                        "bowl_1@0.100,0.000->plate_1@0.000,0.200")]
                         }.items():
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    text = report(tmp_path)
    assert "**not met** (2 pairs; missed: A1/0)" in text
    assert "**not met** (1 pairs; false transports: B1/0)" in text
    assert "the prompt does not parse" in text
    assert "median / p90: 0.0 / 3.5 cm (4 referents)" in text   # errors 0, 0, 5 and 0 cm


def test_the_openpi_example_report_cuts_the_trace_into_episodes_and_scores_them():
    """`sim_clients.libero.openpi_example.report`: the proxy's trace of the example's one
    connection cut at its derived episodes, paired in order with the example's; a boundary
    counts where it has the example's reason (connection, prompt, a jump for a task's next
    trial), referents where their labels are the goal's, and the registration error is measured."""
    from sim_clients.libero.openpi_example import report

    def line(e, derived=None, boundary=None, cause="policy", type_="akita_black_bowl"):
        r = {"derived_episode": e, "cause": cause, "type": type_}
        if derived:
            r["derived"] = derived
        if boundary:
            r["boundary"] = boundary
        return r

    trace = [line("s1-e1", "unknown-4@0.100,0.000->plate-1@0.000,0.200", "connection"),
             line("s1-e1", "unknown-4@0.100,0.000->plate-1@0.000,0.200"),
             line("s1-e2", None, "jump 0.300 m", cause="no registered instance matches the object 'the black bowl'"),
             line("s1-e3", "cookies-1@0.000,0.000->plate-1@0.000,0.230", "prompt", type_="cookies")]
    goal = {"object_type": "akita_black_bowl", "destination_class": "plate", "object_xy": [0.1, 0.03],
            "destination_xy": [0.0, 0.2]}
    truth = [{"task": 0, "trial": 0, "clauses": [goal]}, {"task": 0, "trial": 1, "clauses": [goal]},
             {"task": 1, "trial": 0, "clauses": [goal]}]
    text = report(trace, truth)
    assert "Episode boundaries as the example's: 3 of 3" in text and "missed: none" in text
    missed = report(trace[:2] + trace[3:], truth)   # the reset went unseen: task 0's trial 1 has no episode
    assert "2 of 3" in missed and "missed: 0/1" in missed and "10.4 / 3.0" in missed
    assert "Referents of the goal's object type and destination class: 1 of 3" in text
    assert "no registered instance matches the object" in text
    assert "median / p90: 3.0 / 8.2 cm (4 referents)" in text   # errors 3, 0, 10.4 and 3 cm
