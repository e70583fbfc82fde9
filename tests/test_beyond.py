"""Mechanisms beyond the paper (`proxy.guidance.beyond`), each off unless switched on: X1, the
grasp-height gate. Fed inputs, outputs checked, no network."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from test_guidance import DEMO_POSTURE, PROFILE, TRUTH, _carry_side, _run_transport, _side, _toward, stats  # noqa: F401  (fixture)

from proxy.config import ConfigError, ProxyConfig
from proxy.guidance import GuidanceConfig, GuidanceEngine
from proxy.guidance import target as tgt
from proxy.guidance.beyond import DEFAULT, Beyond, BeyondError
from proxy.guidance.gate import Gate
from proxy.server import ProxyServer
from proxy.side_channel import Entity
from sim_clients.benchmark.run import proxy_flags
from stats.schema import Stats

X1 = GuidanceConfig(profile=PROFILE, beyond=Beyond.parse("X1"))
GAIN = lambda engine: engine.kappa_p * PROFILE.pos_scale  # noqa: E731  (metres per unit command)


def _closing(rows=10, z=0.0):
    """A chunk that closes the gripper where the hand is (or moving by `z` units a row)."""
    chunk = np.zeros((rows, 7))
    chunk[:, 2] = z
    chunk[:, 6] = 1.0
    return chunk


def _landed(stats, config=X1):
    """An engine whose S4 transport (the policy headed for box_2) handed back over box_1 (G8)."""
    engine = GuidanceEngine(stats, config)
    side = _side()
    engine.observe(side)
    engine.on_chunk(_toward(engine, side["reguide/ee_pos"], (-0.15, 0.0, 0.06)))
    d, ee, _ = _run_transport(engine, side)
    assert "hand-back" in d.info["cause"]
    return engine, side, ee


def _band(stats):
    top = 0.04   # box_1's top: centre 0.02, half-height 0.02
    lo, mid, hi = stats.type("box").close_band
    return top + lo, top + mid, top + hi


def _heights(engine, ee, chunk, rows=5):
    z = [float(ee[2])]
    for row in chunk[:rows]:
        z.append(z[-1] + GAIN(engine) * row[2])
    return np.array(z)


def test_X1_the_close_height_band_is_mined_where_the_demonstrator_closed(stats):
    """The synthetic demonstrator closes at its grasp point, 1 cm under the top of the box."""
    lo, mid, hi = stats.type("box").close_band
    assert lo == pytest.approx(TRUTH.grasp_offset[2], abs=1e-3) and lo <= mid <= hi
    assert hi == pytest.approx(TRUTH.grasp_offset[2], abs=1e-3)
    assert stats.globals.close_band == stats.type("box").close_band   # one type: the pool is that type


def test_X1_a_close_above_the_band_is_held_open_and_released_inside_it(stats):
    engine, side, ee = _landed(stats)
    lo, mid, hi = _band(stats)
    assert ee[2] > hi
    d = engine.on_chunk(_closing())
    assert d.info["mode"] == "policy" and d.info["gate"] == 1 and "grasp-height gate" in d.info["event"]
    z = _heights(engine, ee, d.chunk)
    above = z[:-1] > hi + 1e-9
    assert np.all(d.chunk[:5, 6][above] == PROFILE.grip_open)   # held open while above the band
    assert z.min() >= lo - 1e-9 and z[-1] == pytest.approx(mid, abs=1e-6)   # into the band, at its median
    assert np.all(np.abs(np.diff(z)) <= engine.s + 1e-9)   # bounded steps
    np.testing.assert_allclose(d.chunk[:, :2], 0.0)   # the lateral motion is the policy's (none)
    ee = ee + [0.0, 0.0, z[-1] - ee[2]]
    engine.observe(side | {"reguide/ee_pos": ee})
    inside = _closing()
    d = engine.on_chunk(inside)
    assert "gate" not in d.info and np.all(d.chunk[:, 6] == PROFILE.grip_close)   # the policy's close goes through
    np.testing.assert_allclose(d.chunk, inside)


def test_X1_the_gate_stands_down_when_the_object_moves(stats):
    engine, side, ee = _landed(stats)
    assert engine.on_chunk(_closing()).info["gate"] == 1
    moved = [dict(e) for e in side["reguide/entities"]]
    moved[0]["pos"] = moved[0]["pos"] + [0.015, 0.0, 0.0]   # box_1 pushed 1.5 cm
    engine.observe(side | {"reguide/entities": moved, "reguide/ee_pos": ee + [0.015, 0.0, 0.0]})
    d = engine.on_chunk(_closing())
    assert "stands down: the object moved" in d.info["event"]
    assert np.all(d.chunk[:, 6] == PROFILE.grip_close)   # the policy's close goes through
    engine.observe(side | {"reguide/entities": moved, "reguide/ee_pos": ee + [0.015, 0.0, 0.0]})
    assert "gate" not in engine.on_chunk(_closing()).info   # and the gate stays down for the stage


def test_X1_the_gate_stands_down_when_the_policy_turns_away(stats):
    engine, side, ee = _landed(stats)
    away = _toward(engine, ee, ee + [0.0, 0.2, 0.1])
    away[:, 6] = 1.0
    d = engine.on_chunk(away)
    assert "stands down: the policy turns away" in d.info["event"] and np.all(d.chunk[:, 6] == PROFILE.grip_close)


@pytest.mark.parametrize("z", [-1.0, -0.3, 0.0, 0.5])
def test_X1_a_gated_chunk_never_goes_below_the_band_nor_the_table(stats, z):
    """Whatever the policy's own vertical motion, the rows the gate holds keep the TCP over the
    band's lower end; for an object lower than the band is deep, over its bottom (the table)."""
    engine, side, ee = _landed(stats)
    lo, _, hi = _band(stats)
    d = engine.on_chunk(_closing(z=z))
    assert d.info["gate"] == 1 and _heights(engine, ee, d.chunk, rows=10).min() >= lo - 1e-9
    thin = Entity("slab", "object", np.array([0.0, 0.0, 0.003]), np.array([1.0, 0, 0, 0]),
                  np.array([0.04, 0.02, 0.003]), "free")
    target = tgt.Target(np.array([0.0, 0.0, 0.05]), np.eye(3), False, 0.05, 0.01, 0.3, None, 0.1, 0.006)
    gate = Gate(n=3, step=engine.s, replan=5, eps=engine.gains.eps)
    gate.arm("slab")
    ee = np.array([0.0, 0.0, 0.05])
    rows, note = gate.apply(_closing(z=z), ee, thin, target, ee, (-0.02, -0.015, -0.01), True, PROFILE,
                            engine.kappa_p)
    assert note is not None and _heights(engine, ee, rows, rows=10).min() >= 0.0 - 1e-9


def test_X1_after_a_hand_back_the_descent_keeps_over_the_table_and_its_depth_is_the_policys(stats):
    """The policy's own descent, gripper open, goes on down past the band: it goes as deep as
    the policy takes it (the twin's T1 grasps deeper than its narrow band), but stops at the
    object's bottom, the table, its lateral motion untouched."""
    engine, side, ee = _landed(stats)
    lo, _, _ = _band(stats)
    under = _toward(engine, ee, ee + [0.003, 0.0, lo - 0.01 - ee[2]])   # 1 cm under the band's lower end
    d = engine.on_chunk(under)
    assert "gate" not in d.info and _heights(engine, ee, d.chunk, rows=10).min() < lo
    engine, side, ee = _landed(stats)
    deep = _toward(engine, ee, ee + [0.003, 0.0, -0.2])   # through the table
    d = engine.on_chunk(deep)
    assert "descent kept over -0.040 m of the top" in d.info["event"] and d.info["gate"] == 0
    assert _heights(engine, ee, d.chunk, rows=10).min() == pytest.approx(0.0, abs=1e-6)   # box_1's bottom
    np.testing.assert_allclose(d.chunk[:, :2], deep[:, :2])
    np.testing.assert_allclose(d.chunk[:, 6], deep[:, 6])


def test_X1_a_close_within_the_position_resolution_of_the_band_goes_through(stats):
    """A close less than epsilon over the band's upper end is a close in the band (the twin's
    T1, 0.1 mm over a band 2 mm wide): the gate lets it through."""
    engine, side, ee = _landed(stats)
    _, _, hi = _band(stats)
    eps = engine.gains.eps
    for over, held in ((eps / 2, False), (2 * eps, True)):
        engine, side, _ = _landed(stats)
        at = np.array([ee[0], ee[1], hi + over])
        engine.observe(side | {"reguide/ee_pos": at})
        d = engine.on_chunk(_closing())
        assert (d.info.get("gate") == 1) is held
        assert bool(d.chunk[0, 6] == PROFILE.grip_open) is held and np.all(d.chunk[1:, 6] == PROFILE.grip_close)


def test_X1_the_gate_holds_for_at_most_n_replans(stats):
    engine, side, ee = _landed(stats)
    for k in range(engine.n):   # a policy that keeps closing where the gate cannot lower it (a stuck hand)
        engine.observe(side | {"reguide/ee_pos": ee})
        assert engine.on_chunk(_closing()).info["gate"] == k + 1
    engine.observe(side | {"reguide/ee_pos": ee})
    d = engine.on_chunk(_closing())
    assert f"held for {engine.n} replans" in d.info["event"] and np.all(d.chunk[:, 6] == PROFILE.grip_close)


def test_X1_is_silent_on_an_episode_the_policy_grasps_by_itself(stats):
    """No hand-back, no gate: the paper-exact method and X1 answer the same chunks, a close in
    the air over the object included."""
    paper, gated = GuidanceEngine(stats, GuidanceConfig(profile=PROFILE)), GuidanceEngine(stats, X1)
    side = _side(ee=(0.112, 0.0, 0.2)) | {"reguide/ee_quat": DEMO_POSTURE}
    ee = np.array(side["reguide/ee_pos"])
    for goal in ((0.112, 0.0, 0.09), (0.112, 0.0, 0.07), (0.112, 0.0, 0.0)):   # in the air, then under the band
        chunks = []
        for engine in (paper, gated):
            engine.observe(side | {"reguide/ee_pos": ee})
            chunk = _toward(engine, ee, goal)
            chunk[3:, 6] = 1.0   # it closes in the air over the object
            chunks.append(engine.on_chunk(chunk))
        assert chunks[0].info["mode"] == chunks[1].info["mode"] == "policy" and "gate" not in chunks[1].info
        np.testing.assert_array_equal(chunks[0].chunk, chunks[1].chunk)
        ee = np.asarray(goal)
    assert gated.first_hand_back is None


def test_X1_refuses_a_statistics_file_without_the_bands_naming_the_command(stats, tmp_path):
    old = json.loads(json.dumps(stats.raw))
    old["version"] = 3
    old["global"].pop("close_band")
    for t in old["types"].values():
        t.pop("close_band")
    path = tmp_path / "v3.json"
    path.write_text(json.dumps(old))
    loaded = Stats.from_json(old, str(path))   # a version 3 file loads: the paper's method needs no band
    assert loaded.globals.close_band is None
    with pytest.raises(BeyondError, match="reguide-stats mine DEMOS -o FILE"):
        Beyond.parse("X1").check(loaded)
    with pytest.raises(ConfigError, match="--beyond: X1 .*reguide-stats mine"):
        ProxyServer(ProxyConfig(upstreams=("ws://127.0.0.1:9",), stats=str(path), beyond="X1"))
    # by default X1 is on where the file holds the bands, and left off, with the reason logged, where not
    assert ProxyServer(ProxyConfig(upstreams=("ws://127.0.0.1:9",), stats=str(path))).beyond == Beyond()
    new = tmp_path / "v4.json"
    new.write_text(json.dumps(stats.raw))
    assert ProxyServer(ProxyConfig(upstreams=("ws://127.0.0.1:9",), stats=str(new))).beyond.gate
    beyond, note = Beyond.resolve(None, loaded)
    assert beyond.ids == DEFAULT - {"X1"} and "X1, on by default, is off" in note and "reguide-stats mine" in note
    assert Beyond.resolve("none", stats) == (Beyond(), None)   # the paper-exact method


def test_beyond_switches_are_named_or_refused():
    assert Beyond.parse("grasp-height-gate").ids == Beyond.parse("x1").ids == {"X1"}
    assert not Beyond.parse(None).gate
    with pytest.raises(ValueError, match="unknown mechanism 'X9'"):
        Beyond.parse("X9")
    with pytest.raises(ConfigError, match="--beyond"):
        ProxyConfig(upstreams=("ws://127.0.0.1:9",), beyond="X9")
    assert proxy_flags("reguide:X1") == ["--beyond", "X1"]
    assert proxy_flags("reguide:X1+A6") == ["--ablation", "A6", "--beyond", "X1"]
    assert proxy_flags("reguide:replace=hold+X1+X2") == ["--replace", "hold", "--beyond", "X1,X2"]
    assert proxy_flags("reguide:zero+X1") == ["--client", "reguide-sim", "--beyond", "X1"]
    # the bench's reguide is the paper-exact method, whatever the proxy's default
    assert proxy_flags("reguide:zero") == ["--client", "reguide-sim", "--beyond", "none"]
    assert proxy_flags("reguide") == proxy_flags("reguide:perception") == ["--beyond", "none"]
    assert proxy_flags("reguide:A6") == ["--ablation", "A6", "--beyond", "none"]
    with pytest.raises(ValueError, match="replace= takes"):
        proxy_flags("reguide:replace=hold+replace=default")


def _stalled_after_hand_back(stats, config):
    """An engine handed back over box_1 whose policy then holds still until S7 certifies a
    second transport (G10); that transport's first decision."""
    engine, side, ee = _landed(stats, config)
    landed = engine.corridor
    hold = np.zeros((10, 7))
    hold[:, 6] = -1
    for k in range(0, 3 * int(stats.globals.N), 5):
        engine.observe(side | {"reguide/ee_pos": ee, "reguide/step": 11 + k})
        d = engine.on_chunk(hold)
        if d.info["mode"] == "transport":
            return engine, landed, d
    raise AssertionError("no second transport")


def test_X2_the_retry_after_a_hand_back_goes_to_the_other_demonstrated_altitude(stats):
    X2 = GuidanceConfig(profile=PROFILE, beyond=Beyond.parse("X2"))
    # the synthetic demonstrator aligns its yaw where it enters: one altitude, nothing else to go to
    same, landed, _ = _stalled_after_hand_back(stats, X2)
    np.testing.assert_allclose(same.transport.target.pos, landed.pos, atol=1e-6)
    box = replace(stats.type("box"), alignment_altitude=stats.type("box").entry_altitude + 0.06)
    stats = replace(stats, types=stats.types | {"box": box})   # a demonstrator that aligned 6 cm higher
    engine, landed, d = _stalled_after_hand_back(stats, X2)
    assert "failure to bind" in d.info["cause"] and "hand-back retry: to the hover altitude (X2)" in d.info["event"]
    retry = engine.transport.target
    assert landed.pos[2] == pytest.approx(0.04 + box.entry_altitude, abs=1e-6)
    assert retry.pos[2] == pytest.approx(0.04 + box.alignment_altitude, abs=1e-6)
    np.testing.assert_allclose(retry.pos[:2], landed.pos[:2], atol=1e-6)   # the same grasp point and posture
    np.testing.assert_allclose(retry.rot, landed.rot, atol=1e-6)
    paper, landed, _ = _stalled_after_hand_back(stats, GuidanceConfig(profile=PROFILE))
    np.testing.assert_allclose(paper.transport.target.pos, landed.pos, atol=1e-6)   # the paper: the same one again
    twice = tgt.retry_target(landed, retry, stats.config.epsilon)   # landed at the hover: back to the entry altitude
    assert twice is landed


def _lifted(stats, config):
    """An engine whose policy grasped box_1 and lifted it 15 cm (the carry stage), and the side
    channel of that carry with the hand at `ee` (dish_2, a rival destination, from `_carry_side`)."""
    engine = GuidanceEngine(stats, config)
    rest = _carry_side((0.1, 0.0, 0.05))
    engine.observe(rest)
    engine.on_chunk(_toward(engine, (0.1, 0.0, 0.05), (0.1, 0.0, 0.05)))
    for z in (0.1, 0.15):
        engine.observe(_carry_side((0.1, 0.0, z)))
        engine.on_chunk(_toward(engine, (0.1, 0.0, z), (0.1, 0.0, z)))
    assert engine.carrying
    return engine


OVER_DISH_2 = np.array([-0.2, 0.25, 0.15])   # the hand, the box 3 cm under it, over dish_2 (a rival)


def _carry_causes(stats, beyond, goals):
    """For each named goal, the cause of the first transport of a carry over dish_2 whose
    chunks head there (3 replans), or None."""
    config = GuidanceConfig(profile=PROFILE, beyond=Beyond.parse(beyond))
    causes = {}
    for name, goal in goals.items():
        engine, causes[name] = _lifted(stats, config), None
        for _ in range(3):
            assert engine.observe(_carry_side(OVER_DISH_2)).query
            d = engine.on_chunk(_toward(engine, OVER_DISH_2, goal))
            if d.info["mode"] == "transport":
                causes[name] = d.info["cause"]
                break
    return causes


@pytest.mark.parametrize("beyond", ["", "X3"])
def test_X3_dwelling_needs_the_predicted_position_to_stay_yet_a_habitual_carry_still_fires(stats, beyond):
    """Over dish_2 (a rival destination), a chunk that carries the box on beyond it (the LIBERO
    transit case: a bottle passing over the bowl) is a dwelling for the paper (S5 at once) and
    none under X3; a chunk that stays over dish_2 (a habitual carry) is one for both."""
    causes = _carry_causes(stats, beyond, {"transit": (-0.55, -0.05, 0.15), "habitual": (-0.2, 0.25, 0.12)})
    assert "dwells at dish_2 (S5)" in causes["habitual"]
    if beyond:
        assert causes["transit"] is None
    else:
        assert "dwells at dish_2 (S5)" in causes["transit"]


@pytest.mark.parametrize("beyond", ["", "X3", "X4"])
def test_X4_a_carry_on_its_way_to_the_instructed_destination_does_not_dwell_yet_a_habitual_carry_fires(stats, beyond):
    """LIBERO's B4 transit case with a short chunk: over dish_2 (a rival), a chunk that moves
    the box 4 cm toward dish_1 (instructed) keeps its predicted position over dish_2, so the
    paper and X3 read a dwelling (S5 at once); under X4 it is on its way, no verdict. A chunk
    that stays over dish_2 (a habitual carry) fires for all three."""
    onward = OVER_DISH_2 + [0.04, 0.0, 0.0]   # still over dish_2's footprint (x -0.28..-0.12), nearer dish_1
    assert _lifted(stats, GuidanceConfig(profile=PROFILE)).gains.s_carry < 0.04   # more than a carry step
    causes = _carry_causes(stats, beyond, {"onward": onward, "habitual": (-0.2, 0.25, 0.12)})
    assert "dwells at dish_2 (S5)" in causes["habitual"]
    if beyond == "X4":
        assert causes["onward"] is None
    else:
        assert "dwells at dish_2 (S5)" in causes["onward"]
