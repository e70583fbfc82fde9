"""Cells as data: a user's cells file is validated, its initial states stored beside it and
replayed by `run`; a malformed file is refused in one line that names the cell and the field."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sim_clients import cell_files
from sim_clients.cells import initial_state
from sim_clients.cli import main as sim_main

CELLS = {"cells": [
    {"cell": "X1", "axis": "Target Object", "anchor": "goal_bowl_plate", "instruction": "put the milk on the plate",
     "clauses": [{"object": "milk_1", "destination": "plate_1", "region": "plate"}],
     "layout": {"replace": {"cream_cheese_1": {"name": "milk_1", "type": "carton"}}, "remove": ["wine_bottle_1"],
                "add": [{"name": "ketchup_1", "kind": "object", "type": "jar", "x": 0.08, "y": 0.06}],
                "move": {"plate_1": {"x": 0.24, "y": -0.12, "jitter": 0.0}}}},
    {"cell": "X2", "axis": "Task Scene", "anchor": "object_milk_basket", "host": "kitchen_counter",
     "instruction": "pick up the milk and place it in the basket"},
]}


@pytest.fixture(scope="module")
def cells_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cells") / "mine.json"
    path.write_text(json.dumps(CELLS))
    cell_files.load.cache_clear()
    cell_files.write_states(path, trials=4)
    return path


def test_a_cells_file_round_trips_with_its_validated_states(cells_file, capsys):
    cells = cell_files.load(cells_file)
    x1, x2 = cells["X1"], cells["X2"]
    names = {e.name for e in x1.task.entities}
    assert {"milk_1", "ketchup_1"} <= names and not {"cream_cheese_1", "wine_bottle_1"} & names
    assert x1.task.placement("plate_1").x == 0.24 and x2.task.host == "kitchen_counter"
    assert cell_files.states_path(cells_file).exists()
    for trial in range(4):  # the stored states are the ones the cell's seeds draw
        want, got = x1.task.sample(x1.seed(trial)), initial_state(x1, trial)
        for name, pose in want.poses.items():
            np.testing.assert_allclose(got.poses[name].pos, pose.pos, atol=1e-6)
    assert sim_main(["cells", "--file", str(cells_file), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["cell"] for r in rows] == ["X1", "X2"] and rows[0]["clauses"][0]["object"] == "milk_1"
    again = json.loads(json.dumps(CELLS))  # what --json prints reads back as the same cells
    again["cells"][1] = {k: rows[1][k] for k in ("cell", "axis", "anchor", "instruction", "host", "clauses")}
    path = cells_file.with_name("again.json")
    path.write_text(json.dumps(again))
    assert cell_files.load(path)["X2"].task == x2.task


def test_run_replays_a_file_cell_against_a_real_openpi_server(cells_file, upstream, tmp_path):
    out = tmp_path / "episodes.jsonl"
    assert sim_main(["run", "--server", upstream.url, "--cells-file", str(cells_file), "--cell", "X1", "--trials", "2",
                     "--max-steps", "10", "--no-grounding", "--out", str(out)]) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["cell"], r["trial"], r["steps"]) for r in records] == [("X1", 0, 10), ("X1", 1, 10)]


def _broken(edit):
    data = json.loads(json.dumps(CELLS))
    edit(data["cells"][0])
    return data


BROKEN = [
    (_broken(lambda c: c.pop("anchor")), "cell X1: field 'anchor' is missing"),
    (_broken(lambda c: c.update(anchor="cook_dinner")), "cell X1: field 'anchor': unknown training task 'cook_dinner'"),
    (_broken(lambda c: c.update(axis="Sideways")), "cell X1: field 'axis' must be one of"),
    (_broken(lambda c: c.update(host="moon")), "cell X1: field 'host' must be one of"),
    (_broken(lambda c: c["clauses"][0].update(object="teapot_1")), "cell X1: field 'clauses[0]': field 'object'"),
    (_broken(lambda c: c["clauses"][0].update(region="lid")), "field 'region': plate_1 has no region 'lid'"),
    (_broken(lambda c: c["layout"]["add"][0].update(type="unicorn")), "field 'layout.add[0]': field 'type'"),
    (_broken(lambda c: c["layout"]["move"]["plate_1"].pop("y")), "field 'layout.move.plate_1': field 'y' is missing"),
    (_broken(lambda c: c["layout"].update(remove=["sofa_1"])), "field 'layout.remove': no entity 'sofa_1'"),
    (_broken(lambda c: c.update(colour="red")), "cell X1: unknown field 'colour'"),
    ({"cells": []}, "with at least one cell"),
]


@pytest.mark.parametrize("data,message", BROKEN, ids=[m for _, m in BROKEN])
def test_a_malformed_file_is_one_line_naming_the_cell_and_field(tmp_path, capsys, data, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    cell_files.load.cache_clear()
    assert sim_main(["cells", "--file", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and str(path) in err


def test_a_cell_that_does_not_validate_is_refused(tmp_path, capsys):
    data = json.loads(json.dumps(CELLS))  # the milk stands off the table's edge: it falls
    data["cells"][0]["layout"]["move"] = {"milk_1": {"x": 1.5, "y": 0.0}}
    path = tmp_path / "onplate.json"
    path.write_text(json.dumps(data))
    cell_files.load.cache_clear()
    assert sim_main(["cells", "--file", str(path), "--write-states"]) == 1
    err = capsys.readouterr().err
    assert "cell X1: does not validate" in err and not cell_files.states_path(path).exists()
