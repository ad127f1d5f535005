"""Text similarity between a query's and a database image's filtered texts, in [0, 1].

Each score takes the two lists of normalised strings and returns ``(score, matched query texts)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial

from rapidfuzz import fuzz

from textinplace.text.normalize import fix_digit_confusions

Score = Callable[[Sequence[str], Sequence[str]], tuple[float, list[str]]]


def paper_score(query: Sequence[str], database: Sequence[str]) -> tuple[float, list[str]]:
    """The paper's formula: |Tq & Tdb| / |Tq| over the sets of strings."""
    query_set = set(query)
    if not query_set:
        return 0.0, []
    matched = sorted(query_set & set(database))
    return len(matched) / len(query_set), matched


def chars_score(query: Sequence[str], database: Sequence[str]) -> tuple[float, list[str]]:
    """The authors' code: characters of the shared strings over the characters of the query's texts."""
    total = sum(len(s) for s in query)
    if total == 0:
        return 0.0, []
    matched = sorted(set(query) & set(database))
    return sum(len(s) for s in matched) / total, matched


def _digits(text: str) -> str:
    return "".join(c for c in fix_digit_confusions(text) if c.isdigit())


def string_similarity(a: str, b: str) -> float:
    """Similarity in [0, 1] that forgives misread letters but never a different number.

    The digit sequences (after the O/I/S/B confusion fix) must agree, so "4O1" ~ "401" and
    "ROOM401" ~ "401" match while "401" and "402" do not. Strings equal after the confusion fix
    score 0.95; others rapidfuzz's ratio, or its partial ratio (one string inside the other)
    weighted by 0.9.
    """
    if a == b:
        return 1.0
    if not a or not b or _digits(a) != _digits(b):
        return 0.0
    if fix_digit_confusions(a) == fix_digit_confusions(b):
        return 0.95
    return max(fuzz.ratio(a, b), 0.9 * fuzz.partial_ratio(a, b)) / 100.0


def fuzzy_score(query: Sequence[str], database: Sequence[str], min_ratio: float = 80.0) -> tuple[float, list[str]]:
    """Length-weighted best similarity of each query text to any database text (pairs under ``min_ratio`` count 0)."""
    total = sum(len(s) for s in query)
    if total == 0 or not database:
        return 0.0, []
    gained, matched = 0.0, []
    for text in query:
        best = max(string_similarity(text, other) for other in database)
        if best * 100.0 >= min_ratio:
            gained += best * len(text)
            matched.append(text)
    return gained / total, sorted(set(matched))


def get_score(name: str, fuzzy_min_ratio: float = 80.0) -> Score:
    """The score function named ``paper``, ``chars`` or ``fuzzy``."""
    if name == "paper":
        return paper_score
    if name == "chars":
        return chars_score
    if name == "fuzzy":
        return partial(fuzzy_score, min_ratio=fuzzy_min_ratio)
    raise ValueError(f"unknown score '{name}'; choose paper, chars or fuzzy")
