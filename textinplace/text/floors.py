"""Which floor a text tells, learned from the map itself.

The paper compares the query's texts with those of each top-K candidate only. A map knows more: a
text (or a fragment of it, such as the hundreds of a room number: "401" and "412" both say floor 4)
seen on one floor only tells the floor even when no candidate shows that very string, and a text
seen on every floor ("EXIT", a hotline number) tells nothing. Both are learned here from the map's
texts and floors, counting images, so that a rare misreading does not hide a strong cue.
"""

from __future__ import annotations

import re
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

_DIGIT_RUN = re.compile(r"\d{3,}")


def fragments(text: str) -> set[str]:
    """The text itself and, for each run of 3+ digits, its leading part with the last two digits
    masked ("S201" -> {"S201", "2##"}, "1203" -> {"1203", "12##"})."""
    found = {text}
    for run in _DIGIT_RUN.findall(text):
        found.add(run[:-2] + "##")
    return found


@dataclass(frozen=True)
class TextStats:
    """Where a text occurs in the map: its most common floor, the share of its images on that floor,
    and the number of distinct places (floor and cell) it is seen at."""

    floor: int
    purity: float
    places: int


def text_statistics(
    images: Iterable[tuple[int, object, Sequence[str]]], expand: Callable[[str], set[str]] = lambda t: {t}
) -> dict[str, TextStats]:
    """Statistics of every text (or every fragment, with ``expand``) over ``(floor, place, texts)``."""
    floors: dict[str, Counter] = defaultdict(Counter)
    places: dict[str, set] = defaultdict(set)
    for floor, place, texts in images:
        for key in set().union(*(expand(t) for t in texts)) if texts else ():
            floors[key][floor] += 1
            places[key].add(place)
    stats = {}
    for key, counts in floors.items():
        floor, count = counts.most_common(1)[0]
        stats[key] = TextStats(floor, count / sum(counts.values()), len(places[key]))
    return stats


class FloorEvidence:
    """Fragments that point to one floor: at least ``min_purity`` of their images lie on it."""

    def __init__(self, images: Iterable[tuple[int, object, Sequence[str]]], min_purity: float = 0.8):
        stats = text_statistics(images, fragments)
        self.floor_of = {key: (s.floor, s.purity) for key, s in stats.items() if s.purity >= min_purity}

    def tells_floor(self, text: str) -> bool:
        """Whether ``text`` (or a fragment of it) points to one floor of the map."""
        return any(fragment in self.floor_of for fragment in fragments(text))

    def votes(self, query_texts: Sequence[str]) -> dict[int, float]:
        """Per floor, the share of the query's floor-telling fragments that point to it (sums to 1 or 0)."""
        tally: Counter = Counter()
        for text in query_texts:
            for fragment in fragments(text):
                if fragment in self.floor_of:
                    floor, purity = self.floor_of[fragment]
                    tally[floor] += purity
        total = sum(tally.values())
        return {floor: weight / total for floor, weight in tally.items()} if total else {}
