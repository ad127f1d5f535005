"""The streaming localiser: floor belief and texts carried across frames."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace

import numpy as np
import pytest
from scenes import draw_place, write_two_floor_dataset

from textinplace.api import FloorView, Localizer, Reranker, Retrieval, build_map
from textinplace.config import Config, ModelConfig, RerankConfig, StreamConfig
from textinplace.datasets.layout import Pose, parse_pose, write_streams
from textinplace.evaluation.report import write_report
from textinplace.evaluation.run import evaluate, simulated_height
from textinplace.fusion import climb, predict, similarity_weights, update
from textinplace.mapstore import MapRecord
from textinplace.stream import Stream, StreamFusion
from textinplace.text.spotter import TextBox

QUAD = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))


def text(value: str) -> TextBox:
    return TextBox(value, 0.99, QUAD)


def twin_map() -> tuple[Reranker, FloorView]:
    """Three places on floors 4 and 5 that look alike; only place 0 shows its floor's door plate."""
    records = []
    for floor in (4, 5):
        for place in range(3):
            texts = [text(f"{floor}01")] if place == 0 else []
            pose = Pose(30.0 * place, 0.0, floor, 0.0)
            records.append(MapRecord(f"f{floor}p{place}", "", pose, texts))
    return Reranker(RerankConfig(), records), FloorView.of([r.pose for r in records])


def retrieval(place: int, favour_floor: int, margin: float = 0.02) -> Retrieval:
    """The top-K of a frame at ``place``: both floors' twins, the one on ``favour_floor`` slightly nearer."""
    index = {4: place, 5: 3 + place}
    near, far = index[favour_floor], index[9 - favour_floor]
    others = [i for i in range(6) if i not in (near, far)]
    distances = np.array([0.30, 0.30 + margin] + [1.2] * len(others))
    return Retrieval(np.array([near, far, *others]), distances)


def campus_map() -> tuple[list[MapRecord], Reranker, FloorView]:
    """Two buildings with the same floors (4 and 5), three places per floor; place 0 shows its floor's door
    plate ("401" in A, "2401" in B), place 2 a room number both buildings have on that floor ("410")."""
    records = []
    for building in ("A", "B"):
        for floor in (4, 5):
            for place in range(3):
                plate = {0: [text(f"{'2' if building == 'B' else ''}{floor}01")], 1: [], 2: [text(f"{floor}10")]}[place]
                pose = Pose(30.0 * place, 0.0, floor, 0.0, building)
                records.append(MapRecord(f"{building}/f{floor}p{place}", "", pose, plate))
    return records, Reranker(RerankConfig(), records), FloorView.of([r.pose for r in records])


def in_building(building: str, floor: int, place: int) -> Retrieval:
    """A frame at ``place`` of ``floor`` in ``building``: its twin on the other floor next, then that
    building's other places; the other building looks alike (the same place a little farther)."""
    first = {"A": 0, "B": 6}[building]
    near, twin = first + 3 * (floor - 4) + place, first + 3 * (5 - floor) + place
    elsewhere = 6 - first + 3 * (floor - 4) + place  # the same place in the other building
    others = [i for i in range(12) if i not in (near, twin, elsewhere)]
    return Retrieval(np.array([near, twin, elsewhere, *others]), np.array([0.30, 0.33, 0.40] + [1.2] * len(others)))


def test_two_buildings_floors_are_told_apart_and_a_stream_walks_into_the_other():
    records, reranker, view = campus_map()
    assert view.names == (("A", 4), ("A", 5), ("B", 4), ("B", 5)) and view.labels() == ["A/4", "A/5", "B/4", "B/5"]
    a4, b4 = view.floors[view.names.index(("A", 4))], view.floors[view.names.index(("B", 4))]
    evidence = reranker.floor_evidence
    assert evidence.votes(["401"]) == {a4: 1.0} and evidence.votes(["2401"]) == {b4: 1.0}
    assert evidence.votes(["410"]) == evidence.votes(["455"]) == {}  # on floor 4 of both: they tell no one floor
    assert evidence.votes(["4"]) == {a4: 0.5, b4: 0.5}  # a floor sign names floor 4 of each building
    numbered = Reranker(RerankConfig(floor_numbering=True), records)  # learned per building: too few here
    assert numbered.floor_evidence.votes(["2401"]) == {b4: 1.0}

    fusion = StreamFusion(reranker, view)
    walk = [("A", 0, [text("401")]), ("A", 1, []), ("A", 2, []), ("B", 0, [text("2401")])]
    walk += [("B", place, []) for place in (1, 2, 1, 2)]
    believed = []
    for t, (building, place, texts) in enumerate(walk):
        fused = fusion.observe(f"t{t}", float(t), in_building(building, 4, place), texts)
        top = int(in_building(building, 4, place).indices[fused.reranked.order[0]])
        believed.append(view.names[int(np.argmax(fused.posterior))])
        assert records[top].pose.building == building and records[top].pose.floor == 4
    assert believed[:3] == [("A", 4)] * 3 and believed[4:] == [("B", 4)] * 4  # moved within two frames
    assert fusion.belief[view.floors.index(b4)] > 0.75  # most of its mass, four frames after the plate

    fusion = StreamFusion(reranker, view)  # no plate in B: its VPR evidence alone moves the belief over, slower
    for t, (building, place, texts) in enumerate(walk[:3] + [("B", place % 3, []) for place in range(16)]):
        fusion.observe(f"t{t}", float(t), in_building(building, 4, place), texts)
    assert view.names[int(np.argmax(fusion.belief))] == ("B", 4)  # A's plate outweighs ~11 frames of VPR alone


def test_fusion_functions():
    weights = similarity_weights(np.array([0.2, 0.4, 1.6]), 0.05)
    assert weights.sum() == pytest.approx(1.0) and weights[0] > weights[1] > weights[2]
    belief = np.array([0.9, 0.1])
    assert predict(belief, 0.0, 0.5).tolist() == belief.tolist()
    moved = predict(belief, 10.0, 0.5)
    assert moved.sum() == pytest.approx(1.0) and moved[0] < 0.9 and moved[1] > 0.1
    assert update(np.array([0.5, 0.5]), np.array([3.0, 1.0])) == pytest.approx([0.75, 0.25])
    assert update(np.array([1.0, 0.0]), np.array([0.0, 2.0])) == pytest.approx([0.0, 1.0])  # never all zero


def test_the_coarse_pass_is_for_the_frames_the_detector_enlarges():
    config = StreamConfig(read_coarse_side=480)
    assert config.coarse_side_for((640, 480), 960) == 480  # a robot's VGA camera, enlarged to 960
    assert config.coarse_side_for((480, 640), 960) == 480  # either way up
    assert config.coarse_side_for((544, 960), 960) == 0  # at the detector's own side: not enlarged
    assert config.coarse_side_for((1280, 720), 960) == 0  # IE Tower's frames: reduced, so read in full
    assert replace(config, read_coarse_frames="all").coarse_side_for((1280, 720), 960) == 480
    assert StreamConfig().coarse_side_for((640, 480), 960) == StreamConfig().read_coarse_side
    assert replace(config, read_coarse_side=0).coarse_side_for((640, 480), 960) == 0
    assert config.coarse_side_for((320, 240), 480) == 0  # no pass under a 480 px detector's own
    assert config.coarse_side_for((640, 480), 960, first=True) == 480  # a stream's first frame too (the default)
    assert replace(config, read_coarse_first=False).coarse_side_for((640, 480), 960, first=True) == 0  # in full
    assert config.coarse_side_for((1280, 720), 960, first=True) == 0
    with pytest.raises(ValueError, match="read_coarse_frames 'some'"):
        StreamConfig(read_coarse_frames="some")
    with pytest.raises(ValueError, match="read_line_width"):
        StreamConfig(read_line_width=0)


def test_a_long_gap_forgets_the_floor_and_a_climb_moves_it():
    belief = np.array([0.9, 0.05, 0.05])
    assert predict(belief, 9.0, 0.0, forget_after_s=10.0).tolist() == belief.tolist()  # no change at 0/s
    assert predict(belief, 25.0, 0.0, forget_after_s=10.0) == pytest.approx([1 / 3] * 3)  # a ride unseen
    names = [(None, 3), (None, 4), (None, 5), ("B", 4)]
    on_three = np.array([1.0, 0.0, 0.0, 0.0])
    assert climb(on_three, names, 0.1, 0.15) == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-6)  # stayed
    assert climb(on_three, names, 2.0, 0.15) == pytest.approx([0.0, 0.0, 1.0, 0.0], abs=1e-6)  # two up
    assert climb(on_three, names, 5.0, 0.15) == pytest.approx([0.0, 0.0, 1.0, 0.0], abs=1e-6)  # past the top
    assert climb(np.array([0.0, 0.0, 0.0, 1.0]), names, -1.0, 0.15)[3] == 1.0  # building B has one floor
    with pytest.raises(ValueError, match="spread"):
        climb(on_three, names, 1.0, 0.0)


def test_a_lift_ride_the_camera_did_not_stream_is_followed_by_the_robots_height():
    """A whole walk on floor 4, then no frame for 25 s (a lift): the stream forgets the floor (it may be
    any); given the robot's height, 3.5 m more after the gap, it is on floor 5 at the first frame."""
    reranker, view = twin_map()
    beliefs = {}
    for heights in (False, True):
        fusion = StreamFusion(reranker, view)
        for t in range(20):
            fusion.observe(f"floor4-{t}", float(t), retrieval(t % 3, 4, 0.05), [], height_m=0.0 if heights else None)
        assert fusion.belief[view.floors.index(4)] > 0.95
        fusion.observe("no height", 20.0, retrieval(2, 4, 0.05), [])  # a frame without one: the last is kept
        fused = fusion.observe("floor5-0", 45.0, retrieval(1, 5, 0.0), [], height_m=3.5 if heights else None)
        beliefs[heights] = fused.posterior[view.floors.index(5)]
    assert beliefs[False] == pytest.approx(0.5, abs=0.01) and beliefs[True] > 0.99
    key = "stream/@1.0@2.0@5@90.0@f5_walk000_003@.jpg"
    assert simulated_height(key, 3.5, 0.5) == simulated_height(key, 3.5, 0.5)  # the same frame, the same height
    assert abs(simulated_height(key, 3.5, 0.5) - 17.5) < 2.5
    with pytest.raises(ValueError, match="floor_height_m"):
        StreamConfig(floor_height_m=0.0)
    with pytest.raises(ValueError, match="finite"):
        StreamFusion(reranker, view).observe("bad", 0.0, retrieval(0, 4), [], height_m=float("nan"))


def test_a_floor_sign_keeps_the_floor_after_it_leaves_the_view():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view)
    fusion.observe("sign", 0.0, retrieval(0, favour_floor=5), [text("401")])
    for t, place in ((1.0, 1), (2.0, 1), (3.0, 2)):
        fused = fusion.observe(f"t{t}", t, retrieval(place, favour_floor=5), [])  # VPR alone says floor 5
        top = int(retrieval(place, 5).indices[fused.reranked.order[0]])
        assert view.image_floors[top] == 4
        assert fused.posterior[view.floors.index(4)] > 0.8
    single = StreamFusion(reranker, view).observe("alone", 0.0, retrieval(2, favour_floor=5), [])
    assert view.image_floors[int(retrieval(2, 5).indices[single.reranked.order[0]])] == 5


def test_the_answer_is_fused_and_the_alternatives_are_the_frames_own():
    """The belief and the carried plate (floor 4, read a frame earlier) pick the answer; the rest of the list
    is the frame's own ranking (its VPR order here), so the top 2 still holds floor 5's look-alike, where
    ``fused`` lists floor 4's three places first."""
    reranker, view = twin_map()
    lists = {}
    for alternatives in ("frame", "fused"):
        fusion = StreamFusion(reranker, view, StreamConfig(alternatives=alternatives))
        fusion.observe("sign", 0.0, retrieval(0, favour_floor=5), [text("401")])
        frame = retrieval(1, favour_floor=5)
        fused = fusion.observe("next", 1.0, frame, [])
        lists[alternatives] = [int(frame.indices[p]) for p in fused.reranked.order]
    assert view.image_floors[lists["frame"][0]] == view.image_floors[lists["fused"][0]] == 4  # the same answer
    assert lists["frame"] == [0, 4, 1, 2, 3, 5]  # floor 4's plate (the carried 401), then the frame's VPR order
    assert view.image_floors[lists["fused"][:3]].tolist() == [4, 4, 4]  # the believed floor fills the top 3
    with pytest.raises(ValueError, match="alternatives"):
        StreamConfig(alternatives="floor")


def test_carried_texts_match_and_support_the_answer():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view)
    fusion.observe("plate", 0.0, retrieval(1, favour_floor=5), [text("401")])
    fused = fusion.observe("next", 1.0, retrieval(0, favour_floor=5), [])
    assert fused.reranked.matched[0] == ["401"]
    assert fused.support == [{"frame": "plate", "age_s": 1.0, "texts": ["401"]}]
    late = StreamFusion(reranker, view, StreamConfig(text_memory_s=5.0, belief_weight=0.0))
    late.observe("plate", 0.0, retrieval(1, favour_floor=5), [text("401")])
    assert late.observe("much later", 60.0, retrieval(0, favour_floor=5), []).support == []


def test_a_lift_ride_changes_the_belief():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view)
    sizes = []  # the state's bytes after each frame (names of one length: each frame's memory the same size)
    for t in range(8):
        fusion.observe(f"floor4-{t:02d}", float(t), retrieval(1, favour_floor=4, margin=0.1), [])
        sizes.append(fusion.nbytes)
    assert fusion.belief[view.floors.index(4)] > 0.9
    posterior = []
    for t in range(8, 40):  # after the lift: floor 5 views, every frame a little more on floor 5
        fused = fusion.observe(f"floor5-{t:02d}", float(t), retrieval(1, favour_floor=5, margin=0.1), [])
        posterior.append(fused.posterior[view.floors.index(5)])
        sizes.append(fusion.nbytes)
    assert posterior[-1] > 0.9 and posterior[0] < posterior[-1]
    kept = StreamConfig().max_frames  # 16 of the 40 frames: the state grows up to them, then no more
    assert len(fusion.memory) == kept and [m.name for m in fusion.memory][0] == f"floor5-{40 - kept:02d}"
    assert sizes[kept - 2] < sizes[kept - 1] and set(sizes[kept - 1 :]) == {sizes[kept - 1]}
    assert fusion.nbytes < 4_000  # 16 frames of ~170 bytes (6 indices, 6 weights, a name); all 40: ~6.8 kB


def test_after_a_whole_walk_on_one_floor_a_lift_ride_moves_the_belief_within_a_few_frames():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view)
    sizes = {}
    for t in range(300):  # five minutes on floor 4, one frame a second
        fusion.observe(f"floor4-{t}", float(t), retrieval(t % 3, favour_floor=4, margin=0.05), [])
        sizes[t] = fusion.nbytes
    assert fusion.belief[view.floors.index(4)] > 0.95
    assert len(fusion.memory) == fusion.config.max_frames and max(sizes.values()) < 64_000
    assert sizes[299] - sizes[fusion.config.max_frames] < 64  # it stops growing with the walk (names aside)
    after = [
        fusion.observe(f"floor5-{t}", 300.0 + t, retrieval(t % 3, favour_floor=5, margin=0.05), [])
        for t in range(1, 31)
    ]
    moved = next(i for i, fused in enumerate(after, start=1) if fused.posterior[view.floors.index(5)] > 0.5)
    assert moved <= 12  # however long the walk before, a few frames of the new floor's evidence suffice
    assert after[-1].posterior[view.floors.index(5)] > 0.95


def test_the_belief_read_policy_skips_frames_while_sure_and_reads_after_a_floor_change():
    reranker, view = twin_map()
    config = StreamConfig(read_policy="belief", read_every=3, vpr_floor_floor=0.5)  # sure after 4 frames
    fusion = StreamFusion(reranker, view, config)
    reads = []
    for t in range(9):  # floor 4, VPR agreeing: once the belief is sure, two of every three go unread
        frame = retrieval(1, favour_floor=4, margin=0.1)
        reads.append(fusion.wants_text(frame))
        fusion.observe(f"f4-{t}", float(t), frame, [], read=reads[-1])
    assert reads[0] and reads.count(True) < 6 and all(any(reads[i : i + 3]) for i in range(7))
    assert fusion.wants_text(retrieval(1, favour_floor=5, margin=0.1))  # VPR now says floor 5: read
    assert StreamFusion(reranker, view).wants_text(retrieval(1, favour_floor=4)) is True  # "always"
    with pytest.raises(ValueError, match="read_policy"):
        StreamConfig(read_policy="never")


def test_the_map_read_policy_reads_where_the_nearest_map_images_show_a_number():
    reranker, view = twin_map()  # place 0 shows its floor's door plate, places 1 and 2 none
    fusion = StreamFusion(reranker, view, StreamConfig(read_policy="map", read_neighbours=2, read_every=3))
    assert fusion.wants_text(retrieval(1, favour_floor=4))  # a stream's first frame is read
    fusion.observe("f4-0", 0.0, retrieval(1, favour_floor=4), [])
    assert not fusion.wants_text(retrieval(1, favour_floor=4))  # no plate near: the gate stays shut
    fusion.observe("f4-1", 1.0, retrieval(1, favour_floor=4), [], read=False)
    assert fusion.wants_text(retrieval(0, favour_floor=5))  # the nearest images show "501" / "401": read
    fusion.observe("f4-2", 2.0, retrieval(2, favour_floor=4), [], read=False)
    assert fusion.wants_text(retrieval(2, favour_floor=4))  # a third unread would exceed read_every - 1
    with pytest.raises(ValueError, match="read_neighbours"):
        StreamConfig(read_policy="map", read_neighbours=0)


def test_the_map_belief_read_policy_reads_only_where_both_gates_would():
    reranker, view = twin_map()  # place 0 shows its floor's door plate, places 1 and 2 none
    config = StreamConfig(read_policy="map-belief", read_neighbours=2, read_every=8, vpr_floor_floor=0.5)
    fusion = StreamFusion(reranker, view, config)
    for t in range(6):  # floor 4 at place 0: the belief grows sure of floor 4
        frame = retrieval(0, favour_floor=4, margin=0.1)
        fusion.observe(f"f4-{t}", float(t), frame, [], read=fusion.wants_text(frame))
    assert fusion.belief[view.floors.index(4)] >= config.read_confidence
    assert not fusion.wants_text(retrieval(0, favour_floor=4, margin=0.1))  # a plate near, but the belief agrees
    assert fusion.wants_text(retrieval(0, favour_floor=5, margin=0.1))  # a plate near and VPR says floor 5
    assert not fusion.wants_text(retrieval(1, favour_floor=5, margin=0.1))  # VPR says floor 5, no plate near
    unsure = StreamFusion(reranker, view, config)
    unsure.observe("f4-0", 0.0, retrieval(0, favour_floor=4), [])
    assert unsure.wants_text(retrieval(0, favour_floor=4))  # one frame seen: the belief is unsure, a plate near
    with pytest.raises(ValueError, match="map-belief"):
        StreamConfig(read_policy="map+belief")


def test_a_read_decided_ahead_follows_the_last_frames_nearest_map_images():
    reranker, view = twin_map()  # place 0 shows its floor's door plate, places 1 and 2 none
    config = StreamConfig(read_policy="map", read_neighbours=2, read_every=8, read_ahead="decide")
    ahead, own = StreamFusion(reranker, view, config), StreamFusion(reranker, view, replace(config, read_ahead="start"))
    for fusion in (ahead, own):
        fusion.observe("f4-0", 0.0, retrieval(0, favour_floor=4), [])  # at the plate
    assert ahead.wants_text(retrieval(1, favour_floor=4)) and ahead.wants_text(None)  # the last frame saw "401"
    assert not own.wants_text(retrieval(1, favour_floor=4))  # its own nearest images show none
    assert own.wants_text(None)  # "start": the last frame's retrieval only says whether to start reading
    ahead.observe("f4-1", 1.0, retrieval(1, favour_floor=4), [])
    assert not ahead.wants_text(retrieval(0, favour_floor=4))  # back at the plate: known one frame late


def test_a_stream_deciding_ahead_reads_beside_the_vpr_branch(localizer, monkeypatch):
    from textinplace.api import Extractor

    deferred, calls = [], []
    read, call = Extractor.read, Extractor.__call__
    monkeypatch.setattr(Extractor, "read", lambda self, *args, **kw: deferred.append(1) or read(self, *args, **kw))
    monkeypatch.setattr(Extractor, "__call__", lambda self, image, **kw: calls.append(kw) or call(self, image, **kw))
    stream = Stream(localizer, StreamConfig(read_policy="map", read_ahead="decide"))
    answers = [stream.push(draw_place(0, 2, jitter=2 * t), float(t)) for t in range(3)]
    assert all(a.floor == 2 and "201" in a.query_texts for a in answers)
    assert not deferred and [kw["read"] for kw in calls] == [True, True, True]  # a first frame is always read
    assert all(a.seconds["sts"] > 0 for a in answers)
    with pytest.raises(ValueError, match="read_ahead"):
        StreamConfig(read_ahead="yes")


def test_a_read_started_ahead_is_taken_when_its_gate_wants_it_and_cancelled_when_not(localizer, monkeypatch):
    from textinplace.api import Extractor, StartedRead

    reads, cancelled, own_gates = [], [], iter([False, True])  # the 2nd and 3rd frames' own gates
    read_branch, wants_text, cancel = Extractor._read, StreamFusion.wants_text, StartedRead.cancel
    monkeypatch.setattr(Extractor, "_read", lambda self, *args: reads.append(1) or read_branch(self, *args))
    monkeypatch.setattr(StartedRead, "cancel", lambda self: cancelled.append(self) or cancel(self))
    monkeypatch.setattr(
        StreamFusion,
        "wants_text",
        lambda self, found, t=None: (found is None or next(own_gates)) if self.memory else wants_text(self, found, t),
    )
    stream = Stream(localizer, StreamConfig(read_policy="map", read_ahead="start"))
    answers = [stream.push(draw_place(0, 2, jitter=2 * t), float(t)) for t in range(3)]
    assert len(reads) <= 3  # the first frame (always read), then one read started beside VPR per frame
    assert len(cancelled) == 1 and cancelled[0].token.cancelled  # the 2nd frame's, given up
    assert answers[1].seconds["sts"] == 0.0 and not answers[1].query_texts  # its own gate said no: cancelled
    assert answers[2].seconds["sts"] > 0 and "201" in answers[2].query_texts  # the started read, taken over
    assert all(a.floor == 2 for a in answers)


def test_a_read_interval_reads_by_the_time_walked_not_the_frame_rate():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view, StreamConfig(read_policy="always", read_interval_s=0.7))
    reads = []
    for t in range(9):  # 4 frames per second: read at 0, 0.75, 1.5 s; the first frame whatever its time
        frame, timestamp = retrieval(0, favour_floor=4), 0.25 * t
        reads.append(fusion.wants_text(frame, timestamp))
        fusion.observe(f"f4-{t}", timestamp, frame, [text("401")] if reads[-1] else [], read=reads[-1])
    assert reads == [True, False, False, True, False, False, True, False, False]
    assert fusion.wants_text(retrieval(0, favour_floor=4))  # no timestamp: the interval cannot hold it back
    with pytest.raises(ValueError, match="read_interval_s"):
        StreamConfig(read_interval_s=-1.0)


def test_a_read_its_retrieval_cannot_change_is_known_before_the_retrieval():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view, StreamConfig(read_policy="map", read_every=3, read_interval_s=0.5))
    assert fusion.read_known(0.0) is True  # a stream's first frame
    fusion.observe("f4-0", 0.0, retrieval(0, favour_floor=4), [text("401")])
    assert fusion.read_known(0.25) is False  # within the read interval
    assert fusion.read_known(1.0) is None  # the map gate needs the frame's nearest map images
    for t in (1.0, 2.0):
        fusion.observe(f"f4-{t}", t, retrieval(1, favour_floor=4), [], read=False)
    assert fusion.read_known(3.0) is True and fusion.wants_text(retrieval(1, favour_floor=4), 3.0)  # read_every


def test_a_stream_with_the_belief_policy_reads_only_the_frames_it_needs(localizer, monkeypatch):
    from textinplace.api import Extractor

    reads = []  # the text branch, beside the VPR branch (a read known without the retrieval) or after it
    read_branch = Extractor._read
    monkeypatch.setattr(Extractor, "_read", lambda self, *args: reads.append(1) or read_branch(self, *args))
    stream = Stream(localizer, StreamConfig(read_policy="belief", read_confidence=0.5, read_every=4))
    first = stream.push(draw_place(0, 2, jitter=6), 0.0)  # the plate "201": read, the belief is floor 2
    answers = [stream.push(without_plate(1 + t % 2, 2), 1.0 + t) for t in range(7)]
    assert first.floor == 2 and "201" in first.query_texts and all(a.floor == 2 for a in answers)
    assert 2 <= len(reads) < 8  # the first frame and every 4th at least; not all of them
    assert [a.seconds["sts"] == 0.0 for a in [first, *answers]].count(True) == 8 - len(reads)


def test_a_gated_stream_searches_the_map_once_per_frame(localizer, monkeypatch):
    searches = []
    retrieve = Localizer.retrieve
    monkeypatch.setattr(Localizer, "retrieve", lambda self, *args: searches.append(1) or retrieve(self, *args))
    stream = Stream(localizer, StreamConfig(read_policy="map"))
    answers = [stream.push(draw_place(0, 2, jitter=6), float(t)) for t in range(3)]
    assert len(searches) == 3 and all(a.floor == 2 for a in answers)  # the gate's search answers the frame
    assert all(a.seconds["retrieval"] > 0 for a in answers)


def test_a_stream_reads_the_frames_the_detector_enlarges_coarse_to_fine(localizer, monkeypatch):
    from textinplace.text.spotter import TextSpotter

    sides = []
    read_lines = TextSpotter.read_lines
    monkeypatch.setattr(TextSpotter, "read_lines", lambda self, *args: sides.append(args[3]) or read_lines(self, *args))
    stream = Stream(localizer, StreamConfig(read_coarse_side=320, read_coarse_first=False))  # frames "upscaled"
    first = stream.push(draw_place(0, 2, jitter=6), 0.0)
    second = stream.push(draw_place(0, 2, jitter=3), 1.0)
    stream.push(draw_place(0, 2, jitter=3, size=(1280, 720)), 2.0)  # over the detector's 960 px: in full
    assert sides == [0, 320, 0]  # the first frame in full, the next (640 px) from a 320 px pass's regions
    assert "201" in first.query_texts and "201" in second.query_texts
    everywhere = Stream(
        localizer, StreamConfig(read_coarse_side=320, read_coarse_frames="all", read_coarse_first=False)
    )
    for t in range(2):
        everywhere.push(draw_place(0, 2, jitter=3, size=(1280, 720)), float(t))
    assert sides[3:] == [0, 320]
    from_the_first = Stream(localizer, StreamConfig(read_coarse_side=320))  # read_coarse_first: the default
    assert "201" in from_the_first.push(draw_place(0, 2, jitter=6), 0.0).query_texts
    from_the_first.push(draw_place(0, 2, jitter=3, size=(1280, 720)), 1.0)
    assert sides[5:] == [320, 0]  # the first frame coarse too; a frame the detector reduces still in full


def test_a_stream_reads_its_lines_from_the_width_it_is_told(localizer, monkeypatch):
    from textinplace.text.spotter import TextSpotter

    widths = []
    read_lines = TextSpotter.read_lines
    monkeypatch.setattr(TextSpotter, "read_lines", lambda self, *a: widths.append(a[5]) or read_lines(self, *a))
    narrow = Stream(localizer, StreamConfig(read_policy="always", read_line_width=128))
    answers = [narrow.push(draw_place(0, 2, jitter=6), float(t)) for t in range(2)]
    assert widths == [128, 128] and all("201" in a.query_texts and a.floor == 2 for a in answers)
    padded = Stream(localizer, StreamConfig(read_policy="always"))
    assert "201" in padded.push(draw_place(0, 2, jitter=6), 0.0).query_texts
    assert widths[2:] == [320]  # rapidocr's padding: the default, as the map is read


def test_a_carrying_stream_reads_a_plate_once_and_a_still_view_not_at_all(localizer, monkeypatch):
    import textinplace.text.spotter as spotter_module
    from textinplace.text.spotter import PPOCRDetector

    crops, detections = [], []
    read_crops, detect = spotter_module.read_crops, PPOCRDetector.whole_probability
    monkeypatch.setattr(spotter_module, "read_crops", lambda c, *a: crops.append(len(c)) or read_crops(c, *a))
    monkeypatch.setattr(PPOCRDetector, "whole_probability", lambda self, x: detections.append(1) or detect(self, x))
    stream = Stream(localizer, StreamConfig(read_policy="always", read_carry=True, read_coarse_side=0))  # in full
    frames = [draw_place(0, 2, jitter=6), draw_place(0, 2, jitter=10), draw_place(0, 2, jitter=10)]
    answers = [stream.push(frame, float(t)) for t, frame in enumerate(frames)]
    assert all("201" in a.query_texts and a.floor == 2 for a in answers)
    assert crops[0] >= 1 and len(crops) == 1  # read in the first frame; the moved plate is carried, not read
    assert len(detections) == 2  # the third frame shows the second's view unmoved: no detector either
    assert 30_000 < stream.nbytes < 64_000  # the thumbnail (256 x 192) and the fusion's frames
    stream.reset()
    assert stream.last_read is None and stream.push(frames[0], 10.0).query_texts == answers[0].query_texts
    assert len(crops) == 2  # after a reset the plate is read again


def test_a_carried_line_is_taken_where_detected_again_unless_it_grew():
    from textinplace.text.spotter import ReadLine, carried_line

    plate = np.array([[100, 50], [160, 50], [160, 80], [100, 80]], np.float32)
    line = ReadLine(tuple(map(tuple, plate)), 0.99, (TextBox("201", 0.99, tuple(map(tuple, plate))),), 30.0)
    moved = carried_line(plate + 4, [line])
    assert moved is not None and moved.words[0].text == "201" and np.allclose(moved.words[0].quad, plate + 4)
    assert carried_line(plate + 40, [line]) is None  # elsewhere: a new line, read
    nearer = np.array([[95, 45], [175, 45], [175, 85], [95, 85]], np.float32)  # 40 px tall against 30
    assert carried_line(nearer, [line]) is None  # nearer, it may read better: read again


def test_timestamps_must_not_go_back():
    reranker, view = twin_map()
    fusion = StreamFusion(reranker, view)
    fusion.observe("a", 5.0, retrieval(0, 4), [])
    with pytest.raises(ValueError, match="earlier"):
        fusion.observe("b", 4.0, retrieval(0, 4), [])


@pytest.fixture(scope="module")
def localizer(tmp_path_factory):
    root = tmp_path_factory.mktemp("stream_map")
    dataset = write_two_floor_dataset(root / "data")
    build_map(dataset / "database", root / "map", ModelConfig(backbone="effnet"), progress=False)
    return Localizer(root / "map")


def without_plate(place: int, floor: int) -> np.ndarray:
    """The view of ``place`` with its door plate painted over (the camera has turned away from it)."""
    image = draw_place(place, floor, jitter=6).copy()
    image[30:115, 240:400] = image[20, 20]
    return image


def test_an_empty_stream_answers_like_a_single_frame(localizer):
    frame = draw_place(1, 2, jitter=6)
    single = localizer.localize(frame)
    streamed = Stream(localizer, StreamConfig(read_coarse_first=False)).push(frame, 0.0)  # read as one frame is
    assert [c.key for c in streamed.candidates] == [c.key for c in single.candidates]
    assert streamed.floor == single.floor == 2
    assert streamed.floor_posterior == pytest.approx(single.floor_posterior)
    assert 0.0 <= single.confidence <= 1.0
    coarse = Stream(localizer).push(frame, 0.0)  # the default: a 640 px first frame read coarse to fine
    assert coarse.query_texts == single.query_texts and coarse.candidates[0].key == single.candidates[0].key


def test_a_stream_keeps_the_floor_it_read_and_skips_bad_frames(localizer, tmp_path):
    stream = Stream(localizer)
    first = stream.push(draw_place(0, 2, jitter=6), 0.0, name="plate")
    assert first.floor == 2 and "201" in first.query_texts
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not a jpeg")
    with pytest.warns(UserWarning, match="skipped"):
        assert stream.push(broken, 0.5) is None
    with pytest.warns(UserWarning, match="skipped"):
        assert stream.push(np.zeros((4, 4), np.uint8), 0.6) is None
    with pytest.warns(UserWarning, match="height nan ignored"):  # the frame is answered, its height not used
        assert stream.push(draw_place(0, 2, jitter=6), 0.7, height_m=float("nan")) is not None
    assert stream.fusion.last_height_m is None
    belief = stream.fusion.belief.copy()
    for t, place in ((1.0, 1), (2.0, 2)):
        answer = stream.push(without_plate(place, 2), t)
        assert not answer.query_texts
        assert answer.floor == 2 and answer.floor_posterior[2] > 0.9
    assert belief[localizer.floor_view.floors.index(2)] > 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stream.reset()
    assert stream.fusion.last_timestamp is None and not stream.fusion.memory


@pytest.fixture(scope="module")
def stream_dataset(tmp_path_factory):
    """The two-floor places; queries with their plate painted over; each query's stream one frame
    under stream/ that still shows the plate (the robot passed it a second before)."""
    from PIL import Image

    from textinplace.datasets.layout import format_name

    root = write_two_floor_dataset(tmp_path_factory.mktemp("stream_eval"))
    (root / "stream").mkdir()
    for query in sorted((root / "queries").iterdir()):
        pose = parse_pose(query)
        place, floor = int(round(pose.x / 30.0)), pose.floor
        Image.fromarray(without_plate(place, floor)).save(query, quality=95)
        name = format_name(Pose(pose.x - 1.0, 0.0, floor, 0.0), f"f{floor}p{place}-before")
        Image.fromarray(draw_place(place, floor, jitter=3)).save(root / "stream" / name, quality=95)
    return root


def write_streams_to(root, frame_for):
    queries = sorted(p.name for p in (root / "queries").iterdir())
    write_streams(root / "streams.csv", [(q, [frame_for(q)], [1.0]) for q in queries])


def write_plate_streams(root):
    """Each query's stream: the frame under stream/ one metre before it, which still shows the plate."""
    names = {parse_pose(p).floor * 100 + int(round(parse_pose(p).x + 1.0)): p.name for p in (root / "stream").iterdir()}
    write_streams_to(root, lambda q: names[parse_pose(q).floor * 100 + int(round(parse_pose(q).x))])


def test_eval_stream_carries_the_plate_to_the_query(stream_dataset):
    write_plate_streams(stream_dataset)
    result = evaluate(
        stream_dataset, Config(ModelConfig(backbone="effnet")), recall_values=(1,), progress=False, stream=True
    )
    overall = result["results"]["all"]
    assert result["queries_with_text"] < result["num_queries"]  # the plates are painted over in the queries
    assert overall["stream"]["R@1"] == 100.0 >= overall["rerank"]["R@1"]
    assert all(q["stream_frames"] for q in result["per_query"])
    assert all(q["stream_telling_frames"] >= 1 for q in result["per_query"])  # the plate frame tells its floor
    for q in result["per_query"]:  # and it votes for the query's own floor
        plate_texts, voted = q["stream_floor_texts"][0]
        assert plate_texts and voted == parse_pose(q["query"]).floor
    assert all(q["stream_support"] for q in result["per_query"] if not q["query_texts"])
    assert set(result["calibration"]) == {"rerank", "stream"}
    assert "fusion" in result["latency_ms"]
    page = write_report(result, stream_dataset / "report.html").read_text()
    assert 'id="streams"' in page and 'id="calibration"' in page and page.count('alt="floor posterior"') == 4


def test_eval_stream_with_the_robots_height_rides_to_the_querys_floor(stream_dataset):
    """Each query's stream: the same place one floor away, plate shown, one second before (a ride the
    camera streamed). Alone, the stream carries the other floor's plate and answers its floor; with the
    robot's height (``stream_heights``) the belief climbs to the query's floor and the plate is dropped."""
    frames = {
        (parse_pose(p).floor, int(round(parse_pose(p).x + 1.0))): p.name for p in (stream_dataset / "stream").iterdir()
    }
    write_streams_to(stream_dataset, lambda q: frames[(3 - parse_pose(q).floor, int(round(parse_pose(q).x)))])
    config = Config(ModelConfig(backbone="effnet"))
    alone = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True)
    riding = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True, stream_heights=True)
    assert riding["results"]["all"]["stream"]["R@1"] == 100.0 > alone["results"]["all"]["stream"]["R@1"]
    assert all(q["stream_support"] == [] for q in riding["per_query"])  # nothing carried up the ride


def test_eval_stream_reads_the_frames_after_the_first_as_told(stream_dataset):
    write_plate_streams(stream_dataset)
    config = Config(ModelConfig(backbone="effnet"))
    queries = sorted(p.name for p in (stream_dataset / "queries").iterdir())
    twin = {q: f"{3 - parse_pose(q).floor}0{round(parse_pose(q).x / 30.0) + 1}" for q in queries}  # other floor
    other_plate = {q: [text(plate)] for q, plate in twin.items()}
    result = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True, stream_texts=other_plate)
    as_read = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True)
    assert [q["rerank_top1"] for q in result["per_query"]] == [q["rerank_top1"] for q in as_read["per_query"]]
    assert result["results"]["all"]["stream"]["R@1"] < as_read["results"]["all"]["stream"]["R@1"] == 100.0


def test_eval_stream_reads_coarse_to_fine_where_a_stream_would_and_keeps_what_it_read(stream_dataset, monkeypatch):
    from textinplace.text.spotter import TextSpotter

    write_plate_streams(stream_dataset)
    model = ModelConfig(backbone="effnet")
    padded = StreamConfig(read_line_width=320)  # lines as the map reads them: only the coarse frames differ
    in_full = Config(model, stream=replace(padded, read_coarse_side=0))
    in_full = evaluate(stream_dataset, in_full, recall_values=(1,), progress=False, stream=True)  # and the maps
    for read in (stream_dataset / ".textinplace").glob("coarse-*.json"):  # left by the tests before, which read so
        read.unlink()
    sides = []
    read_lines = TextSpotter.read_lines
    monkeypatch.setattr(TextSpotter, "read_lines", lambda self, *args: sides.append(args[3]) or read_lines(self, *args))
    config = Config(model, stream=replace(padded, read_coarse_side=320, read_coarse_first=False))
    first = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True)
    assert sides == [320] * first["num_queries"]  # each query, its stream's second frame; not the first frames
    again = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True)
    assert len(sides) == first["num_queries"]  # read once, then kept
    assert [q["stream_top1"] for q in again["per_query"]] == [q["stream_top1"] for q in first["per_query"]]
    assert [q["rerank_top1"] for q in first["per_query"]] == [q["rerank_top1"] for q in in_full["per_query"]]
    first_too = evaluate(
        stream_dataset,
        replace(config, stream=replace(config.stream, read_coarse_first=True)),
        recall_values=(1,),
        progress=False,
        stream=True,
    )
    assert len(sides) == 2 * first["num_queries"]  # now each stream's first frame too, the queries kept
    assert all(q["stream_floor_texts"][0][0] for q in first_too["per_query"])  # its plate read coarse to fine
    assert [q["rerank_top1"] for q in first_too["per_query"]] == [q["rerank_top1"] for q in in_full["per_query"]]


def test_eval_stream_reads_every_stream_frame_from_a_narrower_width_when_told(stream_dataset, monkeypatch):
    from textinplace.text.spotter import TextSpotter

    write_plate_streams(stream_dataset)
    model = ModelConfig(backbone="effnet")
    padded = Config(model, stream=StreamConfig(read_coarse_side=0, read_line_width=320))
    padded = evaluate(stream_dataset, padded, recall_values=(1,), progress=False, stream=True)  # and the maps
    for read in (stream_dataset / ".textinplace").glob("coarse-*.json"):  # left by the tests before
        read.unlink()
    widths = []
    read_lines = TextSpotter.read_lines
    monkeypatch.setattr(TextSpotter, "read_lines", lambda self, *a: widths.append(a[5]) or read_lines(self, *a))
    config = Config(model, stream=StreamConfig(read_coarse_side=0, read_line_width=128))
    narrow = evaluate(stream_dataset, config, recall_values=(1,), progress=False, stream=True)
    frames = {f for q in narrow["per_query"] for f in [*q["stream_frames"], q["query"]]}
    assert widths == [128] * len(frames) and len(frames) == 2 * narrow["num_queries"]  # each frame once, narrow
    cached = json.loads(next((stream_dataset / ".textinplace").glob("coarse-*.json")).read_text())
    assert sum(name.startswith("lines128/0/") for name in cached) == len(frames)
    assert [q["rerank_top1"] for q in narrow["per_query"]] == [q["rerank_top1"] for q in padded["per_query"]]
    assert narrow["results"]["all"]["stream"]["R@1"] == padded["results"]["all"]["stream"]["R@1"] == 100.0
    monkeypatch.setattr(TextSpotter, "read_lines", lambda self, *a: [] if a[5] == 64 else read_lines(self, *a))
    blind = Config(model, stream=StreamConfig(read_coarse_side=0, read_line_width=64, read_coarse_first=False))
    blind = evaluate(stream_dataset, blind, recall_values=(1,), progress=False, stream=True)
    assert not any(q["stream_floor_texts"][0][0] for q in blind["per_query"])  # the first frame read so too


def test_eval_stream_never_answers_a_query_with_its_own_stream(stream_dataset):
    # each query's stream is the database image of its own place: its only positive (places are 30 m apart)
    own = {
        (parse_pose(p).floor, round(parse_pose(p).x)): f"database/{p.name}"
        for p in (stream_dataset / "database").iterdir()
    }
    write_streams_to(stream_dataset, lambda q: own[parse_pose(q).floor, round(parse_pose(q).x)])
    result = evaluate(
        stream_dataset, Config(ModelConfig(backbone="effnet")), recall_values=(1, 5), progress=False, stream=True
    )
    overall = result["results"]["all"]
    assert overall["stream"] == {"R@1": 0.0, "R@5": 0.0}  # had the frame been allowed, it would be the answer
    assert overall["vpr"]["R@5"] == 100.0  # the single-frame protocol still finds it
    for query in result["per_query"]:
        assert query["stream_excluded"] == query["stream_frames"]
        assert query["stream_top1"] not in query["stream_frames"]


def test_streams_file_errors_name_the_line(tmp_path):
    from textinplace.datasets.layout import LayoutError, read_streams

    for side, names in (("database", ["a.jpg", "b.jpg"]), ("queries", ["q.jpg", "b.jpg"]), ("stream", ["s.jpg"])):
        (tmp_path / side).mkdir()
        for name in names:
            (tmp_path / side / name).write_bytes(b"")
    with pytest.raises(LayoutError, match="no streams file"):
        read_streams(tmp_path)

    def check(body: str, message: str) -> None:
        (tmp_path / "streams.csv").write_text("query,frames,seconds\n" + body)
        with pytest.raises(LayoutError, match=message):
            read_streams(tmp_path)

    check("x.jpg,a.jpg,1\n", "query 'x.jpg' is not under")
    check("q.jpg,zz.jpg,1\n", "streams.csv:2: frame 'zz.jpg' is under none")
    check("q.jpg,b.jpg,1\n", "under database and queries; write it as SIDE/b.jpg")
    check("q.jpg,q.jpg,1\n", "in its own stream")
    check("q.jpg,a.jpg s.jpg,1 2\n", "oldest \\(largest\\) first")
    check("q.jpg,a.jpg,soon\n", "seconds must be numbers")
    (tmp_path / "streams.csv").write_text("query,frames\nq.jpg,a.jpg queries/b.jpg s.jpg\n")
    streams = read_streams(tmp_path)
    assert streams["q.jpg"].frames == (("database", "a.jpg"), ("queries", "b.jpg"), ("stream", "s.jpg"))
    assert streams["q.jpg"].seconds == (3.0, 2.0, 1.0)


def test_localize_stream_from_a_folder_and_a_video(localizer, tmp_path):
    import json

    import cv2
    from PIL import Image
    from typer.testing import CliRunner

    from textinplace.cli import app

    frames = [draw_place(0, 2, jitter=6), without_plate(1, 2), without_plate(2, 2)]
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(folder / f"{i:03d}.jpg", quality=95)
    (folder / "001b.jpg").write_bytes(b"broken")  # skipped with a warning, the stream goes on
    video = tmp_path / "walk.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 2.0, (640, 480))
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    runner = CliRunner()
    for source, step, times in ((folder, "1.0", [0.0, 1.0, 3.0]), (video, "0.5", [0.0, 0.5, 1.0])):
        result = runner.invoke(
            app, ["localize", str(localizer.store.root), str(source), "--stream", "--step", step, "--json"]
        )
        assert result.exit_code == 0, result.output
        answers = json.loads(result.stdout[result.stdout.index("[") :])
        assert [a["t"] for a in answers] == times
        assert [a["floor"] for a in answers] == [2, 2, 2]
        assert answers[-1]["floor_posterior"]["2"] > 0.9
    carrying = runner.invoke(
        app,
        ["localize", str(localizer.store.root), str(video), "--stream", "--step", "0.5", "--json"]
        + ["--read-carry", "--read-interval", "0.75"],
    )
    assert carrying.exit_code == 0, carrying.output  # the second frame comes 0.5 s after the first: not read
    assert [a["floor"] for a in json.loads(carrying.stdout[carrying.stdout.index("[") :])] == [2, 2, 2]
    bad = runner.invoke(app, ["localize", str(localizer.store.root), str(video), "--stream", "--read-interval", "-1"])
    assert bad.exit_code == 2 and "read_interval_s" in bad.output
    missing = runner.invoke(app, ["localize", str(localizer.store.root), str(tmp_path / "nothing.mp4"), "--stream"])
    assert missing.exit_code == 2 and "expected a folder of images or a video file" in missing.output
