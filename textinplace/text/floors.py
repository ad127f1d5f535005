"""Which floor a text tells, learned from the map itself.

The paper compares the query's texts with those of each top-K candidate only. A map knows more: a
text (or a fragment of it, such as the hundreds of a room number: "401" and "412" both say floor 4)
that occurs on one floor only tells the floor even when no candidate shows that very string. This
module learns, from the map's texts and floors, the fragments that point to one floor, and scores
how strongly a query's texts point to each candidate's floor.
"""

from __future__ import annotations

import re
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence

_DIGIT_RUN = re.compile(r"\d{3,}")


def fragments(text: str) -> set[str]:
    """The text itself and, for each run of 3+ digits, its leading part with the last two digits
    masked ("S201" -> {"S201", "2##"}, "1203" -> {"1203", "12##"})."""
    found = {text}
    for run in _DIGIT_RUN.findall(text):
        found.add(run[:-2] + "##")
    return found


class FloorEvidence:
    """Fragments that point to one floor, learned from ``(floor, place, texts)`` of the map's images.

    A fragment is kept when at least ``min_purity`` of the distinct places where it occurs lie on one
    floor (and it occurs at ``min_places`` places or more).
    """

    def __init__(
        self, images: Iterable[tuple[int, object, Sequence[str]]], min_places: int = 1, min_purity: float = 0.8
    ):
        places: dict[str, set] = defaultdict(set)
        for floor, place, texts in images:
            for text in texts:
                for fragment in fragments(text):
                    places[fragment].add((floor, place))
        self.floor_of: dict[str, tuple[int, float]] = {}
        for fragment, seen in places.items():
            if len(seen) < min_places:
                continue
            floor, count = Counter(f for f, _ in seen).most_common(1)[0]
            if count / len(seen) >= min_purity:
                self.floor_of[fragment] = (floor, count / len(seen))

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
