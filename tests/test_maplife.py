"""A map that lives with its buildings (issue 24): removing and replacing images through the API, the CLI
and the service, merging runs, the change log, and one service over several buildings' maps."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scenes import draw_place
from serving import TEST_MODEL, build_test_map, copy_map, encode, running_service
from typer.testing import CliRunner

from textinplace.api import Localizer, Reranker, build_map
from textinplace.cli import app
from textinplace.datasets.layout import Pose, format_name, load_eval_dataset
from textinplace.evaluation.recall import positives
from textinplace.mapstore import MapStore
from textinplace.stream import Stream
from textinplace.synth import generate

TOKEN = "maplife-token-for-tests"
runner = CliRunner()


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_test_map(tmp_path_factory.mktemp("maplife"))


def query(place: int, floor: int) -> np.ndarray:
    return draw_place(place, floor, jitter=6)


def cli(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.output


def test_a_removal_is_answered_at_once_and_the_map_statistics_follow(built, tmp_path):
    localizer = Localizer(copy_map(built[1], tmp_path / "map"))
    stream = Stream(localizer)
    first = stream.push(query(1, 2), 0.0, "t0")
    removed = first.candidates[0].key
    assert first.floor == 2 and first.candidates[0].matched_texts == ["202"]
    before = localizer.reranker
    localizer.change([removed], [], np.zeros((0, localizer.store.descriptor_dim), np.float32))
    after = localizer.reranker
    assert after is not before and len(after.database_texts) == len(localizer.records) == 5
    remaining = Reranker(localizer.config, MapStore.open(localizer.store.root).records())
    assert "202" in before.floor_evidence.floor_of and "202" not in after.floor_evidence.floor_of
    assert after.floor_evidence.floor_of == remaining.floor_evidence.floor_of
    assert after.database_texts == remaining.database_texts  # and the idf filter: learnt from what is left
    single = localizer.localize(query(1, 2))
    assert removed not in [c.key for c in single.candidates]
    frame = stream.push(query(1, 2), 1.0, "t1")  # a stream goes on over the smaller map
    assert removed not in [c.key for c in frame.candidates]
    assert all(m.indices.max() < 5 for m in stream.fusion.memory)  # its memory renumbered
    fresh = Localizer(localizer.store.root, extractor=localizer.extractor)  # as deployed: rebuilt from the records
    assert fresh.reranker.database_texts == after.database_texts
    assert [c.key for c in fresh.localize(query(0, 1)).candidates] == [
        c.key for c in localizer.localize(query(0, 1)).candidates
    ]


def write_run(folder, floor: int, places: int = 3) -> list[str]:
    """A new mapping run of ``floor`` (the same places, another visit): its keys."""
    folder.mkdir(parents=True)
    keys = []
    for place in range(places):
        name = format_name(Pose(30.0 * place, 0.0, floor, 0.0), f"remap{place}")
        Image.fromarray(draw_place(place, floor, jitter=3)).save(folder / name, quality=95)
        keys.append(name)
    return keys


def test_index_names_the_building_of_a_run_and_grows_a_map_of_several(tmp_path):
    east, west = tmp_path / "east", tmp_path / "west"
    write_run(east, floor=1, places=2)
    write_run(west, floor=1, places=2)  # the same names: a key both buildings have
    code, output = cli("index", east, tmp_path / "map", "--backbone", "effnet", "--building", "west wing")
    assert code == 2 and "A-Z a-z 0-9" in output and not (tmp_path / "map").exists()  # before any extraction
    assert cli("index", east, tmp_path / "map", "--backbone", "effnet", "--building", "east")[0] == 0
    assert MapStore.open(tmp_path / "map").building == "east"
    code, output = cli("index", west, tmp_path / "map", "--backbone", "effnet", "--building", "west")
    assert (
        code == 2 and "as another building's" in " ".join(output.split()) and len(MapStore.open(tmp_path / "map")) == 2
    )
    for path in sorted(west.iterdir()):
        path.rename(path.with_name(path.name.replace("remap", "west")))
    code, output = cli("index", west, tmp_path / "map", "--backbone", "effnet", "--building", "west")
    assert code == 0, output
    store = MapStore.open(tmp_path / "map")
    assert sorted(store.buildings) == ["east", "west"] and len(store) == 4
    assert sorted({r.pose.building for r in store.records()}) == ["east", "west"]
    again = tmp_path / "west-again"
    write_run(again, floor=1, places=1)
    for path in again.iterdir():
        path.rename(path.with_name(path.name.replace("remap", "west-again")))
    code, output = cli("map", "replace", tmp_path / "map", again, "--floor", "1", "--building", "west")
    assert code == 0, output
    kept = MapStore.open(tmp_path / "map").records()  # west's floor 1 re-mapped, east's left as it was
    assert sorted((r.pose.building, r.key.split("@")[-2]) for r in kept) == [
        ("east", "remap0"),
        ("east", "remap1"),
        ("west", "west-again0"),
    ]


def test_cli_remove_replace_merge_and_log(built, tmp_path):
    map_dir = copy_map(built[1], tmp_path / "map")
    keys = [r.key for r in MapStore.open(map_dir).records()]
    code, output = cli("map", "remove", map_dir, "nope.jpg", keys[0])
    assert code == 2 and "nope.jpg not in the map; nothing was changed" in " ".join(output.split())
    code, output = cli("map", "building", map_dir, "west wing")
    assert code == 2 and "A-Z a-z 0-9" in output
    assert len(MapStore.open(map_dir)) == 6 and MapStore.open(map_dir).building is None

    run = tmp_path / "run"
    new_keys = write_run(run, floor=1)
    code, output = cli("map", "replace", map_dir, run, "--floor", "2")
    assert code == 2 and "not on floor 2" in output  # a run of floor 1 does not replace floor 2
    code, output = cli("map", "replace", map_dir, run, "--floor", "1")
    assert code == 0, output
    replaced = MapStore.open(map_dir)
    assert sorted(r.key for r in replaced.records()) == sorted([k for k in keys if "@2@" in k] + new_keys)

    # the same by hand: remove floor 1, build the run as its own map, merge the two
    by_hand = copy_map(built[1], tmp_path / "by-hand")
    assert cli("map", "remove", by_hand, "--where", "floor=1")[0] == 0
    build_map(run, tmp_path / "run-map", TEST_MODEL, progress=False).close()
    code, output = cli("map", "merge", by_hand, tmp_path / "run-map", tmp_path / "merged")
    assert code == 0, output
    merged = Localizer(tmp_path / "merged")
    again = Localizer(map_dir, extractor=merged.extractor)
    for place, floor in ((0, 1), (2, 1), (1, 2)):
        image = query(place, floor)
        assert [c.key for c in merged.localize(image).candidates] == [c.key for c in again.localize(image).candidates]

    code, output = cli("map", "log", map_dir, "--json")
    actions = [(c["action"], len(c["keys"])) for c in json.loads(output)]
    assert actions[-3:] == [("removed", 3), ("added", 3), ("compacted", 0)]  # 3 of 9 positions: compacted
    assert cli("map", "log", map_dir)[0] == 0


def test_one_service_serves_two_buildings_and_removes_by_key(built, tmp_path):
    north, south = copy_map(built[1], tmp_path / "north"), copy_map(built[1], tmp_path / "south")
    MapStore.open(south).set_building("south")
    removed = next(r.key for r in MapStore.open(south).records() if "f2p1" in r.key)
    keys = [r.key for r in MapStore.open(north).records() if r.key != removed]
    with running_service(north, tmp_path / "log.txt", str(south), env={"TEXTINPLACE_TOKEN": TOKEN}) as service:
        with service.client(TOKEN) as client, service.client() as anonymous:
            listed = client.get("/v1/maps").json()
            assert [(m["name"], m["building"], m["frame_id"]) for m in listed] == [
                ("north", None, "north/map"),
                ("south", "south", "south/map"),
            ]
            image = {"image": ("q.jpg", encode(query(1, 2)))}
            assert anonymous.delete(f"/v1/maps/south/images/{removed}").status_code == 401
            assert client.delete("/v1/maps/south/images/nope.jpg").status_code == 404
            assert client.post("/v1/maps/east/localize", files=image).status_code == 404
            gone = client.delete(f"/v1/maps/south/images/{removed}")
            assert gone.status_code == 200 and gone.json() == {"key": removed, "images": 5}
            south_answer = client.post("/v1/maps/south/localize", files=image).json()
            north_answer = client.post("/v1/maps/north/localize", files=image).json()
            plain = client.post("/v1/localize", files=image).json()  # the first map
            assert south_answer["pose"]["header"]["frame_id"] == "south/map"
            assert removed not in [c["key"] for c in south_answer["candidates"]]
            assert north_answer["candidates"][0]["key"] == removed and plain["candidates"] == north_answer["candidates"]
            assert client.get("/v1/maps/south").json()["images"] == 5 and client.get("/v1/map").json()["images"] == 6
            assert client.delete(f"/v1/images/{removed}").status_code == 200  # the plain route: the first map
            assert client.get("/v1/map").json()["images"] == 5
            MapStore.open(north).remove([keys[0]])  # another process changes a served map
            refused = client.delete(f"/v1/images/{keys[1]}")
            assert refused.status_code == 409 and "Restart the service" in refused.json()["detail"]
    assert len(MapStore.open(south)) == 5 and len(MapStore.open(north)) == 4 and keys[1] in MapStore.open(north)
    assert [c.action for c in MapStore.open(south).log()][-1] == "removed"


CAMPUS_QUERIES = 10  # per building: enough to compare answers, cheap on two shared cores


@pytest.fixture(scope="module")
def campus(tmp_path_factory):
    """Two rendered tiny buildings (seeds 1 and 2, both floors 0 and 1) and their maps in one folder."""
    root = tmp_path_factory.mktemp("campus")
    for name, seed in (("east", 1), ("west", 2)):
        generate(root / name, "tiny", seed=seed, progress=False)
        store = build_map(root / name / "database", root / "maps" / name, TEST_MODEL, progress=False)
        store.set_building(name)
        store.close()
    return root


def recall_at_1(top_keys: list[str], building) -> float:
    """R@1 of the answered keys against the queries' positives (same floor, 10 m)."""
    dataset = load_eval_dataset(building)
    names = [p.name for p in dataset.database]
    truth = positives(dataset.database_poses, dataset.query_poses[:CAMPUS_QUERIES])
    return 100.0 * np.mean([names.index(Path(k).name) in t for k, t in zip(top_keys, truth)])


def test_a_campus_service_answers_each_building_as_its_map_alone(campus, tmp_path):
    with running_service(campus / "maps", tmp_path / "log.txt") as service, service.client() as client:
        assert [(m["name"], m["frame_id"]) for m in client.get("/v1/maps").json()] == [
            ("east", "east/map"),
            ("west", "west/map"),
        ]
        extractor = None
        for name in ("east", "west"):
            queries = load_eval_dataset(campus / name).queries[:CAMPUS_QUERIES]
            served = []
            for path in queries:
                answer = client.post(f"/v1/maps/{name}/localize", params={"top": 1}, files={"image": path.read_bytes()})
                assert answer.status_code == 200 and answer.json()["pose"]["header"]["frame_id"] == f"{name}/map"
                served.append(answer.json()["candidates"][0]["key"])
            alone = Localizer(campus / "maps" / name, extractor=extractor)
            extractor = alone.extractor
            by_itself = [alone.localize(path, top=1).candidates[0].key for path in queries]
            assert served == by_itself  # the same top-1 for every query: R@1 is the map's own
            assert recall_at_1(served, campus / name) == recall_at_1(by_itself, campus / name)

        # a robot walks from one building into the other: its client names the building it is in
        walk = [("east", p) for p in load_eval_dataset(campus / "east").queries[:3]]
        walk += [("west", p) for p in load_eval_dataset(campus / "west").queries[:3]]
        for step, (name, path) in enumerate(walk):
            params = {"stream": "robot", "timestamp": float(step), "top": 1}
            answer = client.post(f"/v1/maps/{name}/localize", params=params, files={"image": path.read_bytes()})
            assert answer.status_code == 200 and answer.json()["pose"]["header"]["frame_id"] == f"{name}/map"
            assert answer.json()["candidates"][0]["key"] in {
                r.key for r in MapStore.open(campus / "maps" / name).records()
            }


def test_a_campus_merged_into_one_map_answers_each_frame_in_its_buildings_frame(campus, tmp_path):
    """east and west (floors 1 and 2 both, their keys alike) merged: one map of two buildings, served alone;
    a stream that walks from east into west is answered with a belief over (building, floor), each answer
    in its building's frame; adding an image without a building, or with an odd one, is refused."""
    merged = tmp_path / "campus"
    assert cli("map", "merge", campus / "maps" / "east", campus / "maps" / "west", merged)[0] == 0
    store = MapStore.open(merged)
    assert store.buildings == ["east", "west"] and len(store) == sum(
        len(MapStore.open(campus / "maps" / name)) for name in ("east", "west")
    )
    assert len({r.key for r in store.records()}) == len(store)  # keys both buildings had got their building's name
    walk = [("east", p) for p in load_eval_dataset(campus / "east").queries[:3]]
    walk += [("west", p) for p in load_eval_dataset(campus / "west").queries[:5]]
    with running_service(merged, tmp_path / "log.txt") as service, service.client() as client:
        info = client.get("/v1/map").json()
        assert info["buildings"] == ["east", "west"] and info["building"] is None
        assert set(info["images_per_floor"]) == {"east/1", "east/2", "west/1", "west/2"}
        answers = []
        for step, (_, path) in enumerate(walk):
            params = {"stream": "robot", "timestamp": float(step), "top": 1}
            answer = client.post("/v1/localize", params=params, files={"image": path.read_bytes()})
            assert answer.status_code == 200, answer.text
            answers.append(answer.json())
        refused = client.post("/v1/images", params={"x": 0, "y": 0, "floor": 0}, files={"image": encode(query(0, 1))})
        assert refused.status_code == 422 and "several buildings (east, west)" in refused.json()["detail"]
        odd = client.post(
            "/v1/images",
            params={"x": 0, "y": 0, "floor": 0, "building": "west wing"},
            files={"image": encode(query(0, 1))},
        )
        assert odd.status_code == 422 and "A-Z a-z 0-9" in odd.json()["detail"]
    assert len(MapStore.open(merged)) == len(store)  # nothing added
    building_of = {r.key: r.pose.building for r in store.records()}
    for answer in answers:
        assert set(answer["floor_posterior"]) == {f"{b}/{f}" for b in ("east", "west") for f in (1, 2)}
        assert answer["pose"]["header"]["frame_id"] == f"{answer['building']}/map"
        assert answer["candidates"][0]["building"] == answer["building"]
        assert sum(answer["floor_posterior"].values()) == pytest.approx(1.0, abs=1e-3)
        assert building_of[answer["candidates"][0]["key"]] == answer["building"]
    # these two renders share their room numbers and look alike to the test model (one frame names the
    # right building about half the time): no evidence tells them apart here, so the belief moving to the
    # other building is tested on a campus whose buildings differ (test_stream)


def test_a_compaction_lets_searches_go_on_while_it_builds(built, tmp_path, monkeypatch):
    localizer = Localizer(copy_map(built[1], tmp_path / "map"))
    descriptor = localizer.store.descriptors([5])[0]
    found: list = []
    real = type(localizer.store.index).compacted

    def slow_compacted(index, keep, generation):  # a search from another thread while the next generation builds
        reader = threading.Thread(target=lambda: found.append(localizer.retrieve(descriptor, k=1)))
        reader.start()
        reader.join(timeout=15)  # under the old lock it waited for the whole compaction
        found.append(reader.is_alive())
        return real(index, keep, generation)

    monkeypatch.setattr(type(localizer.store.index), "compacted", slow_compacted)
    keys = [r.key for r in localizer.records]
    localizer.change(keys[:2], [], np.zeros((0, localizer.store.descriptor_dim), np.float32))  # 2 of 6: compacted
    assert len(found) == 2 and found[-1] is False, "the search waited for the compaction"
    assert localizer.records[int(found[0].indices[0])].key == keys[5]  # the new view, the old index generation
    assert localizer.store.generation == 1 and len(localizer.store.index) == 4
    assert localizer.records[int(localizer.retrieve(descriptor, k=1).indices[0])].key == keys[5]
