"""Normalisation, filters (digits, idf, llm over a loopback server), scores and re-ranking."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import numpy as np
import pytest

from textinplace.config import LLMConfig
from textinplace.rerank import Reranked, answer_first, rerank
from textinplace.text.filters import LLM_SYSTEM_PROMPT, IdfFilter, LLMFilter, compose, digit_filter
from textinplace.text.normalize import fix_digit_confusions, normalize_text, trim_edge_punctuation
from textinplace.text.scores import chars_score, fuzzy_score, get_score, paper_score, string_similarity


def test_normalize_and_digit_confusions():
    assert normalize_text("Room 4O1.") == "ROOM4O1"
    assert normalize_text("Room 4O1.", fix_confusions=True) == "ROOM401"
    assert normalize_text("fire-hydrant") == "FIREHYDRANT"
    assert [fix_digit_confusions(t) for t in ("4O1", "5l2", "B2", "EXIT", "4F")] == ["401", "512", "B2", "EXIT", "4F"]
    trimmed = [trim_edge_punctuation(t) for t in ("Shops,", "(EXIT)", " B1. ", "Coca-Cola", "...", "#3")]
    assert trimmed == ["Shops", "EXIT", "B1", "Coca-Cola", "", "#3"]


def test_digit_filter_and_composition():
    assert digit_filter(["EXIT", "401", "4F", "FIREHYDRANT"]) == ["401", "4F"]
    map_texts = [(f, (f, 0, 0), ["EXIT", f"{f}01", "12345"]) for f in range(1, 6)]
    map_texts += [(1, (1, c, 0), ["CAFE"]) for c in range(5)]  # one floor, five places
    map_texts += [(2, (2, 0, 0), ["2"])] * 9 + [(3, (3, 0, 0), ["2"])]  # one misreading on floor 3
    idf = IdfFilter(map_texts, min_purity=0.8, max_places=3)
    assert idf(["2"]) == ["2"]
    assert idf(["EXIT", "301", "12345", "UNSEEN"]) == ["301", "UNSEEN"]
    assert idf(["CAFE"]) == [] and IdfFilter(map_texts, max_places=5)(["CAFE"]) == ["CAFE"]
    assert compose([digit_filter, idf])(["EXIT", "301", "12345", "CAFE"]) == ["301"]


def test_scores():
    assert paper_score(["401", "4F"], ["401", "EXIT"]) == (0.5, ["401"])
    assert chars_score(["401", "4F"], ["401"]) == (3 / 5, ["401"])
    assert paper_score([], ["401"]) == (0.0, [])
    assert string_similarity("4O1", "401") == 0.95
    assert string_similarity("ROOM401", "401") >= 0.8
    assert string_similarity("401", "402") == 0.0
    assert string_similarity("ROOM401", "ROOM402") == 0.0
    assert fuzzy_score(["4O1"], ["401"]) == (pytest.approx(0.95), ["4O1"]) and fuzzy_score(["4O1"], ["402"])[0] == 0.0
    assert chars_score(["4O1"], ["401"])[0] == 0.0  # exact matching misses the OCR error
    with pytest.raises(ValueError, match="unknown score"):
        get_score("cosine")


def test_rerank_is_stable_and_keeps_vpr_order_without_text():
    candidates = [["EXIT"], ["401"], ["402"], ["401", "4F"], []]
    result = rerank(["401"], candidates, paper_score)
    assert result.order.tolist() == [1, 3, 0, 2, 4]  # ties keep the VPR order
    assert result.matched[0] == ["401"]
    unchanged = rerank([], candidates, paper_score)
    assert unchanged.order.tolist() == [0, 1, 2, 3, 4] and not unchanged.scores.any()


class ChatHandler(BaseHTTPRequestHandler):
    requests: list[dict] = []
    reply = "4F, 401"

    def do_POST(self):  # noqa: N802 - the http.server API
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        ChatHandler.requests.append({"path": self.path, "body": body, "auth": self.headers.get("Authorization")})
        payload = json.dumps({"choices": [{"message": {"role": "assistant", "content": ChatHandler.reply}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload)

    def log_message(self, *args):
        pass


@pytest.fixture()
def chat_server():
    server = HTTPServer(("127.0.0.1", 0), ChatHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    ChatHandler.requests.clear()
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


def test_llm_filter_uses_the_authors_prompt_caches_and_applies_the_digit_rule(chat_server, tmp_path):
    ChatHandler.reply = "4F, 401, EXIT"
    llm = LLMFilter(LLMConfig(base_url=chat_server, model="tiny", api_key="k"), cache_file=tmp_path / "cache.json")
    assert llm(["4F", "401", "EXIT", "12345"]) == ["4F", "401"]  # EXIT kept by the LLM, dropped by digits
    assert llm(["401", "4F", "EXIT", "12345"]) == ["401", "4F"]  # same set: answered from the cache
    assert len(ChatHandler.requests) == 1
    request = ChatHandler.requests[0]
    assert request["path"] == "/v1/chat/completions" and request["auth"] == "Bearer k"
    assert request["body"]["messages"][0]["content"] == LLM_SYSTEM_PROMPT
    assert (
        request["body"]["messages"][1]["content"]
        == 'Query text: "4F 401 EXIT 12345". Answer the distinctive texts only.'
    )
    assert LLMFilter(LLMConfig(base_url=chat_server), cache_file=tmp_path / "cache.json").cache  # persisted
    ChatHandler.reply = "None"
    assert llm(["EXIT"]) == []


def test_llm_filter_falls_back_to_digits_with_a_warning():
    llm = LLMFilter(LLMConfig(base_url="http://127.0.0.1:9/v1", model="m", timeout_s=0.5))
    with pytest.warns(UserWarning, match="LLM filter failed"):
        assert llm(["EXIT", "401"]) == ["401"]


def test_rerank_arrays_are_numpy():
    result = rerank(["1"], [["1"]], chars_score)
    assert isinstance(result.order, np.ndarray) and result.scores.tolist() == [1.0]


def test_floor_evidence_learns_room_number_hundreds_from_the_map():
    from textinplace.text.floors import FloorEvidence, fragments

    assert fragments("S201") == {"S201", "2##"}
    images = [(4, (4, i), [f"4{i:02d}", "EXIT2"]) for i in range(1, 6)]
    images += [(5, (5, i), [f"5{i:02d}", "EXIT2"]) for i in range(1, 6)]
    evidence = FloorEvidence(images)
    assert evidence.votes(["412"]) == {4: 1.0}  # never seen, but its hundreds say floor 4
    assert evidence.votes(["EXIT2"]) == {}  # on both floors: tells nothing
    assert evidence.votes(["503", "EXIT2"]) == {5: 1.0}
    bonus = 0.5 * np.array([evidence.votes(["412"]).get(f, 0.0) for f in (5, 4, 5)])
    assert rerank(["412"], [["501"], ["401"], ["502"]], paper_score, bonus).order.tolist() == [1, 0, 2]


def test_floor_numbering_points_an_unseen_room_number_to_its_floor():
    from textinplace.text.floors import FloorEvidence

    images = [(f, (f, i), [f"{f}{i:02d}"]) for f in (3, 4, 6) for i in range(1, 4)]
    images += [(5, (5, 0), ["LIFT"]), (5, (5, 1), ["601"])]  # floor 5 shows no room of its own; a stair sign
    learned = FloorEvidence(images, numbering=True)
    assert learned.offsets == {0: 9, -1: 1} and "6##" in learned.mixed  # 6## on floors 6 (3) and 5 (1)
    assert learned.votes(["512"]) == {5: 1.0}  # never seen "5##": the rule says floor 5
    assert learned.votes(["712"]) == {}  # no floor 7 in this map
    assert FloorEvidence(images).votes(["512"]) == {}  # without the rule
    assert learned.tells_floor("512") and not FloorEvidence(images).tells_floor("512")
    assert learned.votes(["612"]) == {}  # the map shows 6## on two floors: the rule does not overrule it
    odd = [(f, (f, i), [f"{f + 1}{i:02d}"]) for f in (1, 2, 3) for i in range(5)]  # rooms numbered one up
    assert FloorEvidence(odd, numbering=True).votes(["450"]) == {3: 1.0}
    assert FloorEvidence(odd[:4], numbering=True).votes(["450"]) == {}  # too few rooms to learn a rule


def test_answer_first_keeps_the_answer_then_the_alternatives_order():
    answer = Reranked(np.array([2, 0, 1, 3]), np.array([3.0, 2.0, 1.0, 0.0]), [["401"], [], [], []])
    frame = Reranked(np.array([0, 1, 2, 3]), np.array([0.5, 0.0, 0.0, 0.0]), [["4"], [], [], []])
    merged = answer_first(answer, frame)
    assert merged.order.tolist() == [2, 0, 1, 3]
    assert merged.scores.tolist() == [3.0, 0.5, 0.0, 0.0] and merged.matched == [["401"], ["4"], [], []]
    empty = Reranked(np.zeros(0, int), np.zeros(0), [])
    assert answer_first(empty, empty) is empty
    with pytest.raises(ValueError, match="rankings of 4 and 0"):
        answer_first(answer, empty)


def test_floor_signs_point_a_plaque_the_map_never_showed_to_its_floor():
    from textinplace.text.floors import FloorEvidence, floor_sign

    signs = ("5", "L5", "5F", "LEVEL5", "PISO12", "B2", "S2", "P1", "3RD")
    assert [floor_sign(t) for t in signs] == [5, 5, 5, 5, 12, -2, -2, -1, 3]
    assert [floor_sign(t) for t in ("412", "EXIT", "5A", "ROOM5")] == [None] * 4
    images = [(f, (f, 0), [f"{f}{i:02d}" for i in range(3)]) for f in (-2, 3, 4, 5)]
    images += [(3, (3, 1), ["0"]), (4, (4, 1), ["0"]), (5, (5, 1), ["7"]), (5, (5, 2), ["3"])]
    signs = FloorEvidence(images, signs=0.5)
    assert signs.votes(["4"]) == {4: 1.0} and signs.votes(["B2"]) == {-2: 1.0}
    assert FloorEvidence(images).votes(["4"]) == {}  # off by default
    assert signs.votes(["3"]) == {3: 1.0} and FloorEvidence(images).votes(["3"]) == {5: 1.0}  # the sign first
    assert signs.votes(["7"]) == {5: 1.0}  # no floor 7 here: what the map learned
    assert signs.votes(["0"]) == {} and floor_sign("00") is None  # a bare zero is texture, not a sign
    assert signs.votes(["9"]) == {}  # not a floor of this map
    assert signs.tells_floor("4") and not FloorEvidence(images).tells_floor("4")


def test_mirrored_a_bare_number_sign_points_to_its_floor_and_its_basement_alike():
    from textinplace.text.floors import FloorEvidence, bare_number

    assert [bare_number(t) for t in ("4", "04", "-4", "B4", "L4", "412")] == [True, True, False, False, False, False]
    images = [(f, (f, 0), [f"X{f}"]) for f in (-4, -2, 2, 3, 4)]
    mirrored = FloorEvidence(images, signs=1.0, mirrored=True)
    assert mirrored.votes(["4"]) == {4: 0.5, -4: 0.5}  # basement 4's plaque without its minus
    assert mirrored.votes(["L4"]) == {4: 1.0} and mirrored.votes(["-4"]) == {-4: 1.0}  # not bare: one floor
    assert mirrored.votes(["3"]) == {3: 1.0}  # no basement 3 in this map
    assert FloorEvidence(images, signs=1.0).votes(["4"]) == {4: 1.0}  # off: the floor it names


def test_a_bare_number_takes_part_only_when_read_surely():
    from textinplace.api import normalised_texts
    from textinplace.config import RerankConfig
    from textinplace.text.spotter import TextBox

    quad = ((0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0))
    boxes = [
        TextBox(text, score, quad) for text, score in [("4", 0.98), ("8", 0.995), ("412", 0.8), ("B4", 0.8), ("1", 0.6)]
    ]
    assert normalised_texts(boxes, RerankConfig()) == ["8", "412", "B4"]  # "4" at 0.98: a likely misreading
    assert normalised_texts(boxes, RerankConfig(bare_number_min_score=0.0)) == ["4", "8", "412", "B4"]
    assert normalised_texts(boxes, RerankConfig(min_text_score=0.9)) == ["8"]
