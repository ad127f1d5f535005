"""The localisation service over HTTP: a real `textinplace serve` on loopback, the drawn two-floor map."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import threading

import numpy as np
import pytest
from PIL import Image
from scenes import draw_place
from serving import build_test_map, copy_map, encode, running_service, serve_command

from textinplace.api import Candidate, Localizer
from textinplace.config import ServiceConfig
from textinplace.datasets.layout import Pose
from textinplace.mapstore import MapStore
from textinplace.service.pose import pose_message
from textinplace.stream import Stream, StreamFusion

TOKEN = "s3cret-token-for-tests"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    return build_test_map(tmp_path_factory.mktemp("service"))


@pytest.fixture(scope="module")
def service(built, tmp_path_factory):
    root = tmp_path_factory.mktemp("served")
    map_dir = copy_map(built[1], root / "map")
    with running_service(map_dir, root / "log.txt", "--max-upload-mb", "2") as running:
        yield running


@pytest.fixture(scope="module")
def client(service):
    with service.client() as client:
        yield client


def png_of(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue()


def query_jpeg(place: int, floor: int) -> bytes:
    return encode(draw_place(place, floor, jitter=6))


def test_localize_answers_the_floor_with_a_ros_pose(client):
    response = client.post("/v1/localize", params={"top": 3}, files={"image": ("q.jpg", query_jpeg(1, 2))})
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["floor"] == 2 and 0 <= answer["confidence"] <= 1
    best = answer["candidates"][0]
    assert (best["floor"], best["x"], best["matched_texts"]) == (2, 30.0, ["202"])
    assert [b["text"] for b in best["matched_boxes"]] == ["202"] and len(best["matched_boxes"][0]["quad"]) == 4
    assert [b["text"] for b in answer["text_boxes"]] == ["202"]
    assert {"decode", "extraction", "sts", "retrieval", "rerank"} <= set(answer["seconds"])
    assert len(answer["candidates"]) == 3
    pose = answer["pose"]
    assert pose["header"]["frame_id"] == "map" and set(pose["header"]["stamp"]) == {"sec", "nanosec"}
    assert pose["pose"]["pose"]["position"] == {"x": 30.0, "y": 0.0, "z": 7.0}  # floor 2 at 3.5 m a floor
    assert pose["pose"]["pose"]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}  # heading 0
    covariance = np.array(pose["pose"]["covariance"]).reshape(6, 6)
    assert np.allclose(covariance, covariance.T) and (np.diag(covariance) > 0).all()
    raw = client.post("/v1/localize", content=query_jpeg(2, 1), headers={"Content-Type": "image/jpeg"})
    assert raw.status_code == 200 and raw.json()["candidates"][0]["matched_texts"] == ["103"]


def test_pose_covariance_is_the_spread_of_the_agreeing_candidates():
    def candidate(x: float, floor: int, heading: float) -> Candidate:
        return Candidate(0, 0, f"{x}", "", Pose(x, 0.0, floor, heading), 0.0, 0.0, [], [])

    config = ServiceConfig()
    message = pose_message([candidate(10, 2, 90), candidate(12, 2, 100), candidate(50, 1, 0)], 2, 3.5, config)
    covariance = np.array(message.pose.covariance).reshape(6, 6)
    floor_var = config.min_position_std_m**2
    assert covariance[0, 0] == pytest.approx((0 + 2**2) / 2 + floor_var)  # the floor-1 candidate does not agree
    assert covariance[1, 1] == pytest.approx(floor_var) and covariance[0, 1] == 0
    assert covariance[5, 5] == pytest.approx(np.radians(10) ** 2 / 2 + np.radians(config.min_yaw_std_deg) ** 2)
    assert covariance[3, 3] == covariance[4, 4] == config.unknown_variance
    assert message.pose.pose.position.z == 2 * config.floor_height_m and message.pose.pose.position.x == 10
    assert message.pose.pose.orientation.z == pytest.approx(np.sin(np.radians(45)))
    assert message.header.stamp.sec == 3 and message.header.stamp.nanosec == 500_000_000
    assert pose_message([], None, 0.0, config) is None


def test_timestamp_is_the_pose_stamp(client):
    answer = client.post(
        "/v1/localize", params={"timestamp": 12.25, "top": 1}, files={"image": ("q.jpg", query_jpeg(0, 1))}
    ).json()
    assert answer["pose"]["header"]["stamp"] == {"sec": 12, "nanosec": 250_000_000}


def test_added_image_is_in_the_map_and_retrievable(client):
    before = client.get("/v1/map").json()
    assert before["images"] == 6 and before["images_per_floor"] == {"1": 3, "2": 3}
    image = draw_place(0, 3)  # a third floor the map has not seen
    added = client.post(
        "/v1/images",
        params={"name": "f3p0", "x": 0, "y": 0, "floor": 3, "heading": 90},
        content=encode(image, "PNG"),
        headers={"Content-Type": "image/png"},
    )
    assert added.status_code == 201, added.text
    key = added.json()["key"]
    assert key == "added/@0.00@0.00@3@90.0@f3p0@.png" and added.json()["images"] == 7
    assert [t["text"] for t in added.json()["texts"]] == ["301"]
    after = client.get("/v1/map").json()
    assert after["images"] == 7 and after["images_per_floor"]["3"] == 1
    answer = client.post("/v1/localize", files={"image": ("q.jpg", query_jpeg(0, 3))}).json()
    assert answer["floor"] == 3 and answer["candidates"][0]["key"] == key
    assert answer["pose"]["pose"]["pose"]["orientation"]["z"] == pytest.approx(np.sin(np.pi / 4))
    thumbnail = client.get(f"/v1/thumbnails/{key}")
    assert thumbnail.status_code == 200 and thumbnail.headers["content-type"] == "image/jpeg"
    assert 0 < float(thumbnail.headers["x-scale"]) <= 1
    again = client.post(
        "/v1/images",
        params={"name": "f3p0", "x": 0, "y": 0, "floor": 3, "heading": 90},
        content=encode(image, "PNG"),
        headers={"Content-Type": "image/png"},
    )
    assert again.status_code == 409
    by_name = client.post("/v1/images", files={"image": ("@30.00@0.00@3@0.0@f3p1@.jpg", encode(draw_place(1, 3)))})
    assert by_name.status_code == 201 and by_name.json()["floor"] == 3 and by_name.json()["x"] == 30.0


def test_each_kind_of_bad_input_gets_its_status_and_one_line(client):
    jpeg = query_jpeg(0, 1)
    cases = {
        "over the size cap": (413, {"content": b"\xff" * (2 * 1024 * 1024 + 1)}),
        "streamed over the size cap": (413, {"content": iter([b"\xff" * 1024 * 1024] * 3)}),
        "over the pixel cap": (413, {"content": png_of(Image.new("L", (8000, 6000)))}),  # 48 MP
        "not an image": (415, {"content": b"hello, this is text"}),
        "truncated": (422, {"content": jpeg[: len(jpeg) // 2]}),
        "tiny": (422, {"content": encode(np.zeros((10, 10, 3), np.uint8), "PNG")}),
        "empty": (422, {"content": b""}),
    }
    for what, (code, body) in cases.items():
        response = client.post("/v1/localize", headers={"Content-Type": "image/jpeg"}, **body)
        assert response.status_code == code, (what, response.text)
        detail = response.json()["detail"]
        assert isinstance(detail, str) and "\n" not in detail and detail, what
    assert client.post("/v1/localize", content=jpeg, headers={"Content-Type": "text/plain"}).status_code == 415
    assert client.post("/v1/localize", files={"other": ("q.jpg", jpeg)}).status_code == 422
    assert client.post("/v1/localize", params={"top": 0}, files={"image": ("q.jpg", jpeg)}).status_code == 422
    assert client.post("/v1/localize", params={"path": "/etc"}, files={"image": ("q.jpg", jpeg)}).status_code == 422
    assert client.post("/v1/images", files={"image": ("plain.jpg", jpeg)}).status_code == 422  # no pose
    bad_name = client.post("/v1/images", params={"name": "a b", "x": 0, "y": 0, "floor": 1}, files={"image": jpeg})
    assert bad_name.status_code == 422 and "image name" in bad_name.json()["detail"]
    for key in ("../../../etc/passwd", "%2e%2e/%2e%2e/etc/passwd", "/etc/passwd"):
        assert client.get(f"/v1/thumbnails/{key}").status_code == 404
    assert client.delete("/v1/streams/nobody").status_code == 404


def test_a_stream_carries_its_floor_belief_until_it_is_dropped(client):
    def push(timestamp: float, place: int = 0, floor: int = 2):
        return client.post(
            "/v1/localize",
            params={"stream": "robot-1", "timestamp": timestamp, "top": 3},
            files={"image": (f"t{timestamp}.jpg", query_jpeg(place, floor))},
        )

    first, second = push(10.0).json(), push(11.0).json()
    assert first["stream"] == "robot-1" and first["floor"] == second["floor"] == 2
    assert second["floor_posterior"]["2"] > first["floor_posterior"]["2"]
    assert first["support"] == [] and second["support"][0]["frame"] == "t10.0.jpg"
    assert second["support"][0]["texts"] == ["201"] and second["pose"]["header"]["stamp"]["sec"] == 11
    late = push(10.5)
    assert late.status_code == 422 and "DELETE /v1/streams/robot-1" in late.json()["detail"]
    assert client.delete("/v1/streams/robot-1").status_code == 204
    assert client.delete("/v1/streams/robot-1").status_code == 404
    fresh = push(0.0).json()  # a new stream: no memory, the single-frame answer
    assert fresh["support"] == [] and fresh["floor_posterior"] == pytest.approx(first["floor_posterior"])
    assert fresh["pose"]["header"]["stamp"] == {"sec": 0, "nanosec": 0}
    assert client.post("/v1/localize", params={"stream": "../x"}, files={"image": query_jpeg(0, 1)}).status_code == 422


def test_a_served_stream_climbs_with_the_robots_height(client):
    """Two views of floor 2's plate; one robot says it went a storey (3.5 m) down between them, the other
    that it stayed: the first one's belief follows the height towards floor 1 against the plate."""

    def push(stream: str, timestamp: float, height: float | str):
        params = {"stream": stream, "timestamp": timestamp, "height": height}
        return client.post("/v1/localize", params=params, files={"image": (f"h{timestamp}.jpg", query_jpeg(0, 2))})

    beliefs = {}
    for stream, after in (("lift-robot", 6.5), ("still-robot", 10.0)):
        assert push(stream, 0.0, 10.0).json()["floor_posterior"]["2"] > 0.9
        beliefs[stream] = push(stream, 1.0, after).json()["floor_posterior"]["1"]
        assert client.delete(f"/v1/streams/{stream}").status_code == 204
    assert beliefs["lift-robot"] > 0.3 and beliefs["still-robot"] < 0.01
    bad = push("lift-robot", 2.0, "up")
    assert bad.status_code == 422 and "height" in bad.text


def test_a_served_stream_with_carried_lines_answers_from_the_plate_it_read(built, tmp_path):
    answers = []
    with running_service(built[1], tmp_path / "log.txt", "--read-policy", "always", "--read-carry") as service:
        with service.client() as client:
            for timestamp in (0.0, 1.0, 2.0):  # a robot standing at the door: the same view three times
                params = {"stream": "robot-3", "timestamp": timestamp}
                answers.append(client.post("/v1/localize", params=params, files={"image": query_jpeg(0, 2)}).json())
    assert [a["floor"] for a in answers] == [2, 2, 2]
    assert all("201" in a["query_texts"] for a in answers)  # read once, then carried (tests/test_stream.py
    # counts the detector and recogniser calls)


def test_a_served_stream_reads_its_frames_as_its_read_policy_says(built, tmp_path):
    reads, floors = [], []
    with running_service(built[1], tmp_path / "log.txt", "--read-policy", "every") as service:
        with service.client() as client:
            for timestamp in (0.0, 1.0, 2.0):
                params = {"stream": "robot-2", "timestamp": timestamp}
                answer = client.post("/v1/localize", params=params, files={"image": query_jpeg(0, 2)}).json()
                reads.append(answer["seconds"].get("sts", 0.0) > 0)
                floors.append(answer["floor"])
            single = client.post("/v1/localize", files={"image": query_jpeg(0, 2)}).json()
            metrics = client.get("/metrics").text
    assert reads == [True, False, False] and floors == [2, 2, 2]  # the first read, then every 8th frame
    assert 'textinplace_stream_frames_total{read="yes"} 1.0' in metrics
    assert 'textinplace_stream_frames_total{read="no"} 2.0' in metrics
    assert single["seconds"]["sts"] > 0 and "201" in single["query_texts"]  # one photo is always read


def test_a_stream_goes_on_over_a_map_that_grew_a_floor(built, tmp_path, monkeypatch):
    localizer = Localizer(copy_map(built[1], tmp_path / "map"))
    stream = Stream(localizer)
    gated = []  # the read gate sees the rows of the map its search returned, also after the map grew
    wants_text = StreamFusion.wants_text
    monkeypatch.setattr(
        StreamFusion,
        "wants_text",
        lambda self, r, *rest: (
            gated.append(len(self.reranker.database_texts) > max(r.indices)) or wants_text(self, r, *rest)
        ),
    )
    before = stream.push(draw_place(0, 1, jitter=6), 0.0, "t0")
    assert before.floor == 1 and set(before.floor_posterior) == {1, 2}
    image = draw_place(0, 3)
    added = localizer.add_image(image, "f3p0.jpg", Pose(0.0, 0.0, 3, 0.0), str(tmp_path / "f3p0.jpg"))
    assert localizer.record("f3p0.jpg") == added and len(localizer.records) == 7
    after = stream.push(draw_place(0, 3, jitter=6), 1.0, "t1")
    assert after.floor == 3 and after.candidates[0].key == "f3p0.jpg" and set(after.floor_posterior) == {1, 2, 3}
    assert sum(after.floor_posterior.values()) == pytest.approx(1.0)
    assert gated == [True]  # the second frame, after the map grew (top-K: every image); a first is always read


def test_metrics_count_requests_stages_and_the_map(client):
    client.post("/v1/localize", files={"image": ("q.jpg", query_jpeg(0, 2))})
    text = client.get("/metrics").text
    assert 'textinplace_requests_total{route="/v1/localize",status="200"}' in text
    assert 'textinplace_stage_seconds_bucket{le="+Inf",stage="extraction"}' in text
    assert 'textinplace_request_seconds_count{route="/v1/localize"}' in text
    assert "textinplace_map_images " in text and 'textinplace_pool_pending{pool="workers"}' in text


def test_sigusr1_prints_the_threads_stacks_and_the_service_goes_on(service, client):
    stacks = service.stacks()
    assert "Thread 0x" in stacks and "most recent call first" in stacks
    assert client.get("/healthz").status_code == 200


def test_cors_is_off(client):
    preflight = client.options(
        "/v1/localize", headers={"Origin": "http://example.com", "Access-Control-Request-Method": "POST"}
    )
    assert "access-control-allow-origin" not in preflight.headers
    assert "access-control-allow-origin" not in client.get("/v1/map", headers={"Origin": "http://x.org"}).headers


def test_token_guards_every_endpoint_but_healthz(built, tmp_path):
    log = tmp_path / "log.txt"
    with running_service(built[1], log, env={"TEXTINPLACE_TOKEN": TOKEN}) as service:
        with service.client() as anonymous, service.client(TOKEN) as allowed, service.client("wrong") as wrong:
            assert anonymous.get("/healthz").status_code == 200
            for method, path in (
                ("GET", "/v1/map"),
                ("GET", "/metrics"),
                ("GET", "/openapi.json"),
                ("POST", "/v1/localize"),
                ("POST", "/v1/images"),
                ("DELETE", "/v1/streams/a"),
                ("GET", "/v1/thumbnails/x.jpg"),
            ):
                for client in (anonymous, wrong):
                    response = client.request(method, path)
                    assert response.status_code == 401, (method, path)
                    assert response.headers["www-authenticate"] == "Bearer"
            assert allowed.get("/v1/map").status_code == 200
            answer = allowed.post("/v1/localize", files={"image": ("q.jpg", query_jpeg(2, 2))})
            assert answer.status_code == 200 and answer.json()["floor"] == 2
    assert TOKEN not in log.read_text() and "/v1/localize" in log.read_text()  # the access log, without it


def test_refuses_a_public_address_without_a_token(built, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "TEXTINPLACE_TOKEN"}
    public = subprocess.run(serve_command(built[1], "--host", "0.0.0.0"), capture_output=True, text=True, env=env)
    assert public.returncode == 2 and "--token-file" in public.stderr
    assert len(public.stderr.strip().splitlines()) == 1
    (tmp_path / "empty").write_text("\n")
    empty = subprocess.run(serve_command(built[1], "--token-file", str(tmp_path / "empty")), capture_output=True)
    assert empty.returncode == 2 and b"empty" in empty.stderr


def test_full_queue_answers_503_with_retry_after(built, tmp_path):
    with running_service(built[1], tmp_path / "log.txt", "--workers", "1", "--queue", "0") as service:
        jpeg = query_jpeg(0, 1)
        statuses: list[tuple[int, str | None]] = []

        def send() -> None:
            with service.client() as client:
                response = client.post("/v1/localize", files={"image": ("q.jpg", jpeg)})
                statuses.append((response.status_code, response.headers.get("retry-after")))

        threads = [threading.Thread(target=send) for _ in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        assert (200, None) in statuses and (503, "1") in statuses
        assert {code for code, _ in statuses} == {200, 503}
        with service.client() as client:
            assert 'textinplace_rejected_total{pool="workers"}' in client.get("/metrics").text


def test_the_page_shows_the_floor_of_a_dropped_photo(service, tmp_path):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed")
    from playwright.sync_api import sync_playwright

    photo = tmp_path / "photo.jpg"
    Image.fromarray(draw_place(2, 2, jitter=6)).save(photo)
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page()
            page.goto(service.url + "/")
            page.set_input_files("#file", str(photo))
            page.wait_for_selector("#floor", timeout=60_000)
            assert page.inner_text("#floor") == "floor 2"
            page.wait_for_function("document.querySelectorAll('figure.candidate canvas').length === 5", timeout=60_000)
            assert "203" in page.inner_text("#candidates")
            assert page.inner_text("#error") == ""
            page.fill("#stream", "page-walk")  # two photos of one stream, the second a storey up
            for rows, height in ((2, "0"), (3, "3.5")):  # a row per answer, the first photo's included
                page.fill("#height", height)
                page.set_input_files("#file", [])
                page.set_input_files("#file", str(photo))
                rows_shown = f"document.querySelectorAll('#history tbody tr').length === {rows}"
                page.wait_for_function(rows_shown, timeout=60_000)
            assert page.inner_text("#error") == ""
        finally:
            browser.close()


def test_stopped_service_leaves_a_clean_map(built, tmp_path):
    map_dir = copy_map(built[1], tmp_path / "map")
    with running_service(map_dir, tmp_path / "log.txt") as service, service.client() as client:
        response = client.post("/v1/images", files={"image": ("@0.00@9.00@1@0.0@extra@.jpg", query_jpeg(0, 1))})
        assert response.status_code == 201
    store = MapStore.open(map_dir)
    assert len(store) == len(store.records()) == 7 and "added/@0.00@9.00@1@0.0@extra@.jpg" in store
