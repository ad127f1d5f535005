"""Discriminative-text filters: keep the texts that say where you are.

- ``digits``: the paper's rule, a text is kept when it holds a digit.
- ``idf``: a text the map shows on several floors or at many places tells nothing about where you
  are ("EXIT", a hotline number); learned from the map itself.
- ``llm``: the authors' prompt to any OpenAI-compatible chat endpoint; the digit rule still applies
  afterwards, and any failure falls back to the digit rule with a warning.

Filters are composed in order; each maps a list of normalised strings to the kept ones.
"""

from __future__ import annotations

import copy
import json
import warnings
from collections.abc import Callable, Collection, Iterable, Sequence
from pathlib import Path

import httpx

from textinplace.atomic import write_atomically
from textinplace.config import LLMConfig
from textinplace.text.floors import TextCounts, TextStats
from textinplace.text.normalize import normalize_text

TextFilter = Callable[[Sequence[str]], list[str]]

LLM_SYSTEM_PROMPT = (
    "Text is extracted from a scene image for place recognition, such as door numbers. Please note that some "
    'texts do not have the localization capabilities and may not be distinctive, such as "Fire Hydrant" "12345" '
    'or "Emergency Exit". If the numbers in the text imply floor information, please make sure they belong to the '
    "same floor. Your task is to filter the discriminative and meaningful text within the query text and respond "
    'following the example format. For example: Query text: "4F 401 Hydrant FUNE Fire K 12345 12561112 1 4". '
    "Answer the distinctive texts only. (If there is no distinctive texts, please reply None.) Your output: 4F, 401, 4"
)


def digit_filter(texts: Sequence[str]) -> list[str]:
    """Keep the texts that contain a digit."""
    return [t for t in texts if any(c.isdigit() for c in t)]


class IdfFilter:
    """Drop the texts the map shows on many floors or at many places.

    In a repetitive building the texts that repeat across floors ("EXIT", "Fire Hydrant", a hotline
    number) are the ones that mislead; a room number seen from several spots of one floor is not.
    A text is kept when at least ``min_purity`` of the map images showing it lie on one floor and
    it is seen at no more than ``max_places`` distinct places; texts the map never shows are kept.

    Args:
        place_texts: for each database image, its floor, its place key (e.g. the floor and a 10 m
            cell) and its normalised texts.
    """

    def __init__(
        self, place_texts: Iterable[tuple[int, object, Sequence[str]]], min_purity: float = 0.8, max_places: int = 10
    ):
        self.counts = TextCounts(place_texts)
        self.min_purity, self.max_places = min_purity, max_places
        self.dropped = {t for t, s in self.counts.stats.items() if self._drops(s)}

    def _drops(self, stats: TextStats | None) -> bool:
        return stats is not None and (stats.purity < self.min_purity or stats.places > self.max_places)

    def without(self, rows: Collection[int]) -> IdfFilter:
        """This filter as if map images ``rows`` were not in the map (see :meth:`FloorEvidence.without`)."""
        changed = self.counts.changes(rows)
        if not changed:
            return self
        kept = copy.copy(self)
        kept.dropped = {t for t in self.dropped if t not in changed} | {t for t, s in changed.items() if self._drops(s)}
        return kept

    def __call__(self, texts: Sequence[str]) -> list[str]:
        return [t for t in texts if t not in self.dropped]


class LLMFilter:
    """Ask a chat-completions endpoint which texts are distinctive (the authors' prompt).

    Answers are cached per set of texts, in memory and, with ``cache_file``, in a JSON file.
    """

    def __init__(self, config: LLMConfig, cache_file: Path | None = None):
        self.config = config.resolved()
        self.cache_file = cache_file
        self.cache: dict[str, list[str]] = {}
        if cache_file is not None and cache_file.is_file():
            self.cache = json.loads(cache_file.read_text())

    def _ask(self, joined: str) -> list[str]:
        headers = {"Authorization": f"Bearer {self.config.api_key}"} if self.config.api_key else {}
        body = {
            "model": self.config.model,
            "temperature": 0,
            "messages": [
                {"role": "system", "content": LLM_SYSTEM_PROMPT},
                {"role": "user", "content": f'Query text: "{joined}". Answer the distinctive texts only.'},
            ],
        }
        url = self.config.base_url.rstrip("/") + "/chat/completions"
        response = httpx.post(url, json=body, headers=headers, timeout=self.config.timeout_s)
        response.raise_for_status()
        answer = str(response.json()["choices"][0]["message"]["content"]).strip()
        if answer.strip(" .").lower() == "none":
            return []
        return [part.strip().strip('"') for part in answer.split(",") if part.strip()]

    def __call__(self, texts: Sequence[str]) -> list[str]:
        if not texts:
            return []
        key = " ".join(sorted(set(texts)))
        if key not in self.cache:
            try:
                kept = {normalize_text(answer) for answer in self._ask(" ".join(texts))}
            except (httpx.HTTPError, KeyError, IndexError, TypeError, ValueError) as error:
                warnings.warn(f"LLM filter failed ({error}); using the digit rule for this query", stacklevel=2)
                return digit_filter(texts)
            self.cache[key] = sorted(kept & set(texts))
            if self.cache_file is not None:
                self._save()
        kept = set(self.cache[key])
        return digit_filter([t for t in texts if t in kept])

    def _save(self) -> None:
        text = json.dumps(self.cache, indent=0, sort_keys=True)
        write_atomically(self.cache_file, lambda tmp: Path(tmp).write_text(text))


def compose(filters: Sequence[TextFilter]) -> TextFilter:
    """Apply ``filters`` in order."""

    def apply(texts: Sequence[str]) -> list[str]:
        kept = list(texts)
        for text_filter in filters:
            kept = text_filter(kept)
        return kept

    return apply
