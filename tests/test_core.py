"""The guidance core's shape: its state machine, its driver contract, its typed statistics and
its constants (issue: the core as an explicit state machine). Driven through the public API."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest

from proxy.guidance import PROFILES, GuidanceConfig, GuidanceEngine
from proxy.guidance.ablations import Ablations
from proxy.guidance.phases import TRANSITIONS, DriverOrderError, Machine, Phase, TransitionError
from stats.constants import MiningConfig
from stats.errors import StatsInputError
from stats.mine import mine
from stats.schema import READABLE, VERSION, Stats, load
from stats.synthetic import SyntheticTruth, make_demos
from tests.test_guidance import _carry_side, _head_for_dish_2, _lifted_engine, _side, _toward

PROFILE = PROFILES["delta-eef"]
TRUTH = SyntheticTruth()
CORE = Path(__file__).parent.parent / "proxy" / "guidance"


def _raw(**config) -> dict:
    return mine(make_demos(30), MiningConfig(pos_scale=TRUTH.pos_scale, rot_scale=TRUTH.rot_scale, **config))


@pytest.fixture(scope="module")
def raw() -> dict:
    return _raw()


@pytest.fixture(scope="module")
def stats(raw) -> Stats:
    return Stats.from_json(raw)


# -- the state machine -----------------------------------------------------------------------


def test_every_phase_has_its_transitions_and_the_machine_refuses_any_other():
    assert set(TRANSITIONS) == set(Phase)
    assert TRANSITIONS[Phase.DONE] == frozenset()
    m = Machine()
    with pytest.raises(TransitionError, match="approach -> escort"):
        m.go(Phase.ESCORT, "an escort with nothing held")
    m.go(Phase.TRANSPORT, "S4")
    with pytest.raises(TransitionError, match="transport -> placing"):
        m.go(Phase.PLACING, "placing what was never grasped")
    m.go(Phase.DESCENT, "landed")
    assert m.phase is Phase.DESCENT and list(m.changes) == ["approach -> transport: S4", "transport -> descent: landed"]
    for phase, targets in TRANSITIONS.items():
        for other in set(Phase) - targets - {phase}:
            m.phase = phase
            with pytest.raises(TransitionError):
                m.go(other, "not in the table")


def test_a_guided_episode_walks_the_phases_of_algorithm_1(stats):
    """S4 -> transport -> hand-back (descent) -> grasp (carry) -> S5 -> placement transport."""
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side()
    assert engine.observe(side).query and engine.phase is Phase.APPROACH
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    assert d.info["mode"] == "transport" and engine.phase is Phase.TRANSPORT and d.info["phase"] == "transport"
    carried = _lifted_engine(stats)
    d = carried.observe(_carry_side((0.1, 0.0, 0.15)))
    assert carried.phase is Phase.CARRY and d.info["interaction"] == "effecting" and d.query
    carried.on_chunk(_toward(carried, (0.1, 0.0, 0.15), (0.1, 0.0, 0.15)))
    _head_for_dish_2(carried, np.array([0.1, 0.0, 0.15]), 3)
    assert carried.phase is Phase.PLACEMENT and carried.transport.place is not None


# -- the driver contract ---------------------------------------------------------------------


def test_calls_out_of_the_driver_contracts_order_raise(stats):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    chunk = np.zeros((10, 7))  # the hand stays unturned: a posture mismatch (S6) starts a transport
    with pytest.raises(DriverOrderError, match="on_chunk without an observe"):
        engine.on_chunk(chunk)
    assert engine.observe(_side()).query and engine.wants_first_frame
    engine.set_first_frame(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(DriverOrderError, match="did not ask for a first frame"):
        engine.set_first_frame(np.zeros((8, 8, 3), np.uint8))
    assert engine.on_chunk(chunk).info["mode"] == "transport"
    with pytest.raises(DriverOrderError):
        engine.on_chunk(chunk)  # once per observation
    d = engine.observe(_side())
    assert not d.query and not engine.wants_first_frame  # the engine answers; the first frame once an episode
    with pytest.raises(DriverOrderError):
        engine.on_chunk(chunk)
    engine.observe(_side())  # observing again is always in order (a driver whose policy failed does)


# -- typed statistics ------------------------------------------------------------------------


def test_statistics_load_as_typed_records(stats):
    assert stats.globals.N >= 1 and stats.config.transports_per_stage == 2
    assert stats.type("box").half_extents_local == pytest.approx((0.04, 0.02, 0.02), abs=1e-3)
    assert stats.cls("dish").profile.distance and stats.slice("box").level in ("task", "type")
    assert stats.cls("no such class") is stats.classes.get("*")


@pytest.mark.parametrize(
    "change, field, message",
    [
        (lambda r: r["global"].pop("kappa_p"), "global/kappa_p", "missing"),
        (lambda r: r["global"].__setitem__("kappa_P", r["global"].pop("kappa_p")), "global/kappa_P", "unknown field"),
        (lambda r: r["types"]["box"].__setitem__("commitment_radius", "wide"), "types/box/commitment_radius",
         "expected a number"),
        (lambda r: r["classes"]["dish"]["profile"].__setitem__("median", [0.1]), "classes/dish/profile",
         "unequal"),
        (lambda r: r["slices"][0].__setitem__("level", "planet"), "slices/0", "unknown slice level"),
        (lambda r: r["config"].__setitem__("upper", 1.5), "config", "outside"),
    ],
)
def test_a_bad_statistics_file_fails_at_load_naming_the_file_and_the_field(raw, tmp_path, change, field, message):
    bad = json.loads(json.dumps(raw))
    change(bad)
    path = tmp_path / "stats.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(StatsInputError, match=rf"stats\.json, field {field}: .*{message}"):
        load(path)


def test_an_old_statistics_file_says_how_to_make_a_new_one(raw, tmp_path):
    old = json.loads(json.dumps(raw)) | {"version": min(READABLE) - 1}   # a version 3 file still loads
    (tmp_path / "old.json").write_text(json.dumps(old))
    with pytest.raises(StatsInputError, match=rf"version {min(READABLE) - 1}; this ReGuide reads version {VERSION}: "
                                              "mine it again with `reguide-stats mine"):
        load(tmp_path / "old.json")


# -- constants -------------------------------------------------------------------------------


def test_the_fixed_height_of_a1_and_a4_is_read_from_the_statistics_file():
    stats = Stats.from_json(_raw(fixed_height=0.2))
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE, ablations=Ablations.parse("A4")))
    side = _side()
    engine.observe(side)
    engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    np.testing.assert_allclose(engine.transport.target.pos, [0.1, 0.0, 0.04 + 0.2])


def test_the_core_holds_no_number_of_its_own():
    """Every number the core's logic uses is a statistic, a declared constant of the file, or a
    named constant (`margins`, or a module's own, with its unit and why); what is left in the
    logic are indices, dimensions and numerical zeros."""
    structural = {0, 1, 2, 3, 4, 1e-6, 1e-9, 1e-12}
    found = {}
    for path in sorted(CORE.glob("*.py")):
        if path.name == "bench.py":  # a benchmark
            continue
        tree = ast.parse(path.read_text())
        named = set()  # module constants, and defaults of configuration fields
        for scope in [tree] + [n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)]:
            for stmt in scope.body:
                if isinstance(stmt, ast.Assign | ast.AnnAssign):
                    named |= {id(n) for n in ast.walk(stmt)}
        for node in ast.walk(tree):
            if (isinstance(node, ast.Constant) and type(node.value) in (int, float) and id(node) not in named
                    and node.value not in structural):
                found.setdefault(path.name, []).append((node.lineno, node.value))
    assert not found


def test_the_engine_reads_no_statistics_by_key():
    """Typed statistics: no module of the core reaches into the file's JSON."""
    for path in CORE.glob("*.py"):
        assert ".raw" not in path.read_text(), path.name


def test_after_a_release_outside_the_destination_the_carry_budget_is_kept(stats):
    engine = _lifted_engine(stats)
    _head_for_dish_2(engine, np.array([0.1, 0.0, 0.15]), 3)
    away = _carry_side((0.0, -0.1, 0.2))
    away["reguide/entities"][0]["pos"] = np.array([0.0, -0.1, 0.02])
    engine.observe(away)
    assert engine.phase is Phase.APPROACH and engine.budgets[(0, True)] == 1


# -- what each phase holds, the strategies, the triggers --------------------------------------


def test_a_transport_carries_the_state_it_returns_to_and_each_reply_names_its_trigger(stats):
    from proxy.guidance.triggers import Trigger
    from sim_clients.loop import trigger

    ids = {t.id for t in Trigger}
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE))
    side = _side()
    engine.observe(side)
    d = engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    assert engine.transport.back is Phase.APPROACH and engine.corridor is None
    assert d.info["trigger"] in ids and d.info["trigger"] == trigger(d.info["cause"])
    carried = _lifted_engine(stats)
    carried.observe(_carry_side((0.1, 0.0, 0.15)))
    carried.on_chunk(_toward(carried, (0.1, 0.0, 0.15), (0.1, 0.0, 0.15)))
    ee = _head_for_dish_2(carried, np.array([0.1, 0.0, 0.15]), 2)
    carried.observe(_carry_side(ee))
    d = carried.on_chunk(_toward(carried, ee, (-0.2, 0.25, 0.15)))   # the third chunk heading for dish_2
    assert carried.phase is Phase.PLACEMENT and carried.transport.back is Phase.CARRY
    assert d.info["trigger"] == "S5" == trigger(d.info["cause"])


@pytest.mark.parametrize("spec, names", [
    ("", {"approach": "ApproachMonitor", "carry": "CarryMonitor", "binding": "Commitment", "rivals": "Rivals",
          "targets": "Demonstrated", "planner": "Planner", "assist": "Assist"}),
    ("A1", {"approach": "NaiveApproach", "carry": "NaiveCarry", "rivals": "NoRivals", "targets": "Fixed",
            "assist": "NaiveAssist"}),
    ("A2", {"rivals": "NoRivals", "binding": "Commitment"}),
    ("A3", {"binding": "Proximity", "approach": "ApproachMonitor"}),
    ("A4", {"targets": "Fixed", "rivals": "Rivals"}),
    ("A5", {"planner": "Clipped"}),
    ("A6", {"assist": "Unassisted"}),
    ("A1,A6", {"assist": "Unassisted", "approach": "NaiveApproach"}),
])
def test_ablations_pick_their_strategies_once(stats, spec, names):
    engine = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE, ablations=Ablations.parse(spec)))
    picked = {k: getattr(v, "__name__", type(v).__name__) for k, v in vars(engine.do).items()}
    assert {k: picked[k] for k in names} == names


def test_no_decision_code_asks_which_ablation_runs():
    """Only `ablations.py` knows the ids (and `beyond.py` those of the mechanisms beyond the
    paper, which the engine asks by name: `config.beyond.gate`); the engine reads
    `config.ablations` once, to build."""
    for path in CORE.glob("*.py"):
        if path.name in ("ablations.py", "beyond.py"):
            continue
        text = path.read_text()
        assert ".ids" not in text and not any(f'"{k}{i}" in' in text for k in "AX" for i in range(1, 7)), path.name
        assert not re.search(r"\bab\.|\.ab\b", text), path.name
        assert text.count("config.ablations") == (path.name == "engine.py"), path.name
