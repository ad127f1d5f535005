"""The service under generated requests (Schemathesis), under a bounded mixed load, and killed mid-write."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from scenes import draw_place
from schemathesis.checks import not_a_server_error
from serving import build_test_map, copy_map, encode, running_service

from textinplace.api import Localizer
from textinplace.mapstore import MapStore

CLIENTS, REQUESTS = 8, 12  # every third request of a client adds an image


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_test_map(tmp_path_factory.mktemp("load"))


@pytest.fixture(scope="module")
def service(built, tmp_path_factory):
    root = tmp_path_factory.mktemp("served")
    map_dir = copy_map(built[1], root / "map")
    with running_service(map_dir, root / "log.txt", "--workers", "2", "--queue", str(CLIENTS)) as running:
        yield running


def test_generated_requests_get_no_server_error(service):
    """Schemathesis against the served OpenAPI, a bounded number of examples per operation."""
    schema = schemathesis.openapi.from_url(f"{service.url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert {op.label for op in operations} >= {"POST /v1/localize", "POST /v1/images", "GET /v1/map"}
    for operation in operations:

        @given(case=operation.as_strategy())
        @settings(
            max_examples=12, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck)
        )
        def call(case):
            case.call_and_validate(checks=[not_a_server_error])

        call()


def test_mixed_load_loses_no_write_and_leaves_a_clean_map(service):
    with service.client() as client:
        start = client.get("/v1/map").json()["images"]
    queries = [encode(draw_place(place, floor, jitter=6)) for place in range(3) for floor in (1, 2)]
    results: list[tuple[str, int, dict]] = []
    failures: list[str] = []

    def run_client(number: int) -> None:
        try:
            send_requests(number)
        except httpx.HTTPError as error:
            failures.append(f"client {number}: {error!r}")

    def send_requests(number: int) -> None:
        with service.client() as client:
            for request in range(REQUESTS):
                if request % 3 == 2:
                    name = f"@{number}.00@{request}.00@1@0.0@c{number}r{request}@.jpg"
                    response = client.post("/v1/images", files={"image": (name, queries[number % 6])})
                    results.append(("add", response.status_code, response.json()))
                else:  # client 0 is a robot's stream, the others single frames
                    params = {"stream": "robot", "timestamp": request} if number == 0 else {}
                    image = ("q.jpg", queries[request % 6])
                    response = client.post("/v1/localize", params=params, files={"image": image})
                    results.append(("localize", response.status_code, response.json()))

    began = time.monotonic()
    threads = [threading.Thread(target=run_client, args=(n,)) for n in range(CLIENTS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=600)
    done = time.monotonic() - began < 600 and len(results) == CLIENTS * REQUESTS
    assert done, f"{len(results)} answers, {failures}; the service's threads:\n{service.stacks()}"
    assert {code for kind, code, _ in results if kind == "localize"} == {200}
    assert {code for kind, code, _ in results if kind == "add"} == {201}
    added = [body["key"] for kind, _, body in results if kind == "add"]
    with service.client() as client:
        assert client.get("/v1/map").json()["images"] == start + len(added)
        for key in added:
            assert client.get(f"/v1/thumbnails/{key}").status_code == 200
        seen = {c["key"] for kind, _, body in results if kind == "localize" for c in body["candidates"]}
        for key in seen:  # every key an answer named was whole in the map
            assert client.get(f"/v1/thumbnails/{key}").status_code == 200
    service.process.terminate()
    service.process.wait(60)
    store = MapStore.open(service.log.parent / "map")
    assert len(store) == len(store.records()) == start + len(added)
    assert all(key in store for key in added)


def test_kill_9_during_writes_keeps_every_acknowledged_image(built, tmp_path):
    map_dir = copy_map(built[1], tmp_path / "map")
    image = encode(draw_place(1, 1))
    acknowledged: list[str] = []
    refused: list[int] = []
    with running_service(map_dir, tmp_path / "log.txt") as service:

        def add_until_killed(number: int) -> None:
            with service.client() as client:
                for request in range(40):
                    name = f"@{request}.00@{number}.00@1@0.0@k{number}r{request}@.jpg"
                    try:
                        response = client.post("/v1/images", files={"image": (name, image)})
                    except httpx.TransportError:
                        return
                    if response.status_code != 201:
                        refused.append(response.status_code)
                        return
                    acknowledged.append(response.json()["key"])

        writers = [threading.Thread(target=add_until_killed, args=(n,)) for n in range(2)]
        for writer in writers:
            writer.start()
        deadline = time.monotonic() + 300
        while len(acknowledged) < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        service.process.kill()  # SIGKILL, with requests in flight
        service.process.wait()
        for writer in writers:
            writer.join(timeout=60)
    assert len(acknowledged) >= 4 and not refused
    store = MapStore.open(map_dir)
    assert len(store) == len(store.records()) >= 6 + len(acknowledged)
    assert all(key in store for key in acknowledged)
    store.close()
    answer = Localizer(map_dir).localize(draw_place(2, 2, jitter=6), top=1)
    assert answer.candidates[0].pose.floor == 2
