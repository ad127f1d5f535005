"""Which floor a text tells, learned from the map itself.

The paper compares the query's texts with those of each top-K candidate only. A map knows more: a
text (or a fragment of it, such as the hundreds of a room number: "401" and "412" both say floor 4)
seen on one floor only tells the floor even when no candidate shows that very string, and a text
seen on every floor ("EXIT", a hotline number) tells nothing. Both are learned here from the map's
texts and floors, counting images, so that a rare misreading does not hide a strong cue.

What is learned is kept as counts (:class:`TextCounts`), so that an evaluation can leave out the
images a query may not retrieve (:meth:`FloorEvidence.without`) by subtracting their contributions,
without learning everything again per query.
"""

from __future__ import annotations

import copy
import re
from collections import Counter, defaultdict
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass

_DIGIT_RUN = re.compile(r"\d{3,}")

PlaceTexts = tuple[int, object, Sequence[str]]  # one map image: its floor, its place key, its texts


def fragments(text: str) -> set[str]:
    """The text itself and, for each run of 3+ digits, its leading part with the last two digits
    masked ("S201" -> {"S201", "2##"}, "1203" -> {"1203", "12##"})."""
    found = {text}
    for run in _DIGIT_RUN.findall(text):
        found.add(run[:-2] + "##")
    return found


def _itself(text: str) -> set[str]:
    return {text}


@dataclass(frozen=True)
class TextStats:
    """Where a text occurs in the map: its most common floor, the share of its images on that floor,
    and the number of distinct places (floor and cell) it is seen at."""

    floor: int
    purity: float
    places: int


def _stats(floors: Counter, places: Counter) -> TextStats | None:
    """The statistics of one key from its images per floor and per place (None: no image left)."""
    floors, places = +floors, +places  # without the floors and places whose count fell to 0
    if not floors:
        return None
    floor, count = floors.most_common(1)[0]
    return TextStats(floor, count / sum(floors.values()), len(places))


class TextCounts:
    """Images per floor and per place of every text key over a map's ``(floor, place, texts)`` rows.

    ``expand`` maps a text to the keys it counts under (the text itself by default; :func:`fragments`
    for floor evidence); an image counts once per key however often it shows it.
    """

    def __init__(self, images: Iterable[PlaceTexts], expand: Callable[[str], set[str]] = _itself):
        self.expand = expand
        self.rows: list[tuple[int, object, frozenset[str]]] = []
        self.floors: dict[str, Counter] = defaultdict(Counter)
        self.places: dict[str, Counter] = defaultdict(Counter)
        self.rows_of: dict[str, list[int]] = defaultdict(list)
        for row, (floor, place, texts) in enumerate(images):
            keys = self.keys(texts)
            self.rows.append((floor, place, keys))
            for key in keys:
                self.floors[key][floor] += 1
                self.places[key][place] += 1
                self.rows_of[key].append(row)
        self.stats = {key: _stats(self.floors[key], self.places[key]) for key in self.floors}

    def keys(self, texts: Sequence[str]) -> frozenset[str]:
        """The keys ``texts`` count under."""
        return frozenset().union(*(self.expand(t) for t in texts))

    def changes(
        self, removed: Collection[int], replaced: Mapping[int, Sequence[str]] | None = None
    ) -> dict[str, TextStats | None]:
        """The statistics of every key that changes when rows ``removed`` leave the map and rows
        ``replaced`` show other texts (row -> its new texts): key -> new statistics, None where no
        image is left. Costs what those rows hold, not what the map holds."""
        replaced = replaced or {}
        floors: dict[str, Counter] = defaultdict(Counter)  # the changes only
        places: dict[str, Counter] = defaultdict(Counter)
        for row in {*removed, *replaced}:
            floor, place, keys = self.rows[row]
            for key in keys:
                floors[key][floor] -= 1
                places[key][place] -= 1
        for row, texts in replaced.items():
            if row in removed:
                continue
            floor, place, _ = self.rows[row]
            for key in self.keys(texts):
                floors[key][floor] += 1
                places[key][place] += 1
        changed = {}
        for key, delta in floors.items():
            if any(delta.values()):
                base_floors, base_places = self.floors.get(key, Counter()), self.places.get(key, Counter())
                changed[key] = _stats(base_floors + delta, base_places + places[key])  # + keeps counts > 0
        return changed


_HUNDREDS = re.compile(r"^(\d+)##$")
_FLOOR_SIGN = re.compile(
    r"^(?:(?P<below>[BSPU]|-)|L|LEVEL|FLOOR|PISO|PLANTA|ETAGE)?\s*(?P<number>\d{1,2})\s*(?:F|ST|ND|RD|TH|OG)?$",
    re.IGNORECASE,
)


def floor_sign(text: str) -> int | None:
    """The floor ``text`` names when it reads as a floor sign, else None: "5", "L5", "5F", "Level 5",
    "Piso 5" -> 5; a basement or parking level "B2", "S2" (sotano), "U2", "P2", "-2" -> -2. A bare "0"
    is not one (the recogniser's commonest misreading of texture)."""
    match = _FLOOR_SIGN.match(text.strip())
    if match is None or match[0].strip("0 ") == "":
        return None
    number = int(match["number"])
    return -number if match["below"] else number


def bare_number(text: str) -> bool:
    """Whether ``text`` is a number alone ("4", "04"): as a floor sign it may be floor 4 or basement 4
    whose "B" or minus the recogniser lost ("-4" on IE Tower's basement 4 also reads "4")."""
    return text.strip().isdigit() and len(text.strip()) <= 2


MIN_NUMBERING_IMAGES = 5  # room numbers the map must show before its numbering rule is trusted


def _numbering(rows: Iterable[tuple[int, frozenset[str]]], split: Callable[[int], tuple[object, int]]) -> Counter:
    """(floor - the leading digits of a room number) over ``(floor, keys)`` rows, an image counting once
    per room-number key it shows: how a building numbers its rooms ("412" on floor 4: offset 0). ``split``:
    a floor -> (its building, its number); with a building (a map of several), counted per building as
    (building, offset)."""
    offsets: Counter = Counter()
    for floor, keys in rows:
        building, level = split(floor)
        for key in keys:
            if match := _HUNDREDS.match(key):
                offset = level - int(match[1])
                offsets[offset if building is None else (building, offset)] += 1
    return offsets


def _rules(offsets: Counter, min_purity: float) -> dict[object, tuple[int, float]]:
    """Per building (None: the map's one building), (offset, share of its room numbers that follow it)
    from ``offsets`` (:func:`_numbering`), when it shows enough room numbers and at least ``min_purity``
    of them follow one offset."""
    per_building: dict[object, Counter] = defaultdict(Counter)
    for key, count in offsets.items():
        building, offset = key if isinstance(key, tuple) else (None, key)
        per_building[building][offset] += count
    rules = {}
    for building, counts in per_building.items():
        total = sum(counts.values())
        offset, count = counts.most_common(1)[0]
        if total >= MIN_NUMBERING_IMAGES and count / total >= min_purity:
            rules[building] = (offset, count / total)
    return rules


class FloorEvidence:
    """Fragments that point to one floor: at least ``min_purity`` of their images lie on it.

    With ``signs`` (a weight in 0-1, 0: off), a text that reads as a floor sign (:func:`floor_sign`:
    "5", "Level 5", "B2") and names a floor of the map points to that floor, whatever the map's
    statistics say of it: a lift lobby's plaque on a floor mapped without it, or a number the map also
    shows elsewhere inside room numbers and misreadings ("8" on floors 0 and 4 of IE Tower).

    With ``mirrored`` too, a bare number ("4", :func:`bare_number`) in a map with both floor 4 and
    basement 4 points to both, equally: the appearance (the VPR evidence) then tells them apart.

    With ``numbering``, the map also learns how its rooms are numbered (the floor minus a room number's
    leading digits, the same for most room numbers it shows); a room number whose leading digits the
    map never shows ("412" where no "4##" was seen) then still points to its floor, weighted by the
    share of the map's room numbers that follow the rule. A fragment the map shows on several floors
    keeps telling nothing.

    ``levels``: for a map of several buildings, each floor (an opaque id) -> (building, floor number):
    the floors are then told apart by building (a text seen on floor 3 of both is on two floors) and the
    numbering is learned per building. None: the floors are one building's own numbers.
    """

    def __init__(
        self,
        images: Iterable[PlaceTexts],
        min_purity: float = 0.8,
        numbering: bool = False,
        signs: float = 0.0,
        mirrored: bool = False,
        levels: Mapping[int, tuple[object, int]] | None = None,
    ):
        self.counts = TextCounts(images, fragments)
        self.min_purity, self.numbering, self.signs, self.mirrored = min_purity, numbering, signs, mirrored
        self.floors = {floor for floor, _, _ in self.counts.rows}
        self.levels = levels
        self._floor_at = {name: floor for floor, name in levels.items()} if levels is not None else None
        self.floor_of = {key: (s.floor, s.purity) for key, s in self.counts.stats.items() if s.purity >= min_purity}
        self.mixed = {key for key, s in self.counts.stats.items() if s.purity < min_purity}
        self.offsets = (
            _numbering(((floor, keys) for floor, _, keys in self.counts.rows), self._split) if numbering else Counter()
        )
        self.rules = _rules(self.offsets, min_purity)

    def _split(self, floor: int) -> tuple[object, int]:
        """A floor -> (its building, None for one building's map; its number)."""
        return (None, floor) if self.levels is None else self.levels[floor]

    def without(self, rows: Collection[int], replaced: Mapping[int, Sequence[str]] | None = None) -> FloorEvidence:
        """This evidence as if map images ``rows`` were not in the map and images ``replaced`` (row ->
        texts) showed other texts: for a query that may not retrieve ``rows``, nothing it uses is
        learned from them. The map's own evidence is left as it was."""
        replaced = replaced or {}
        changed = self.counts.changes(rows, replaced)
        if not changed:
            return self
        evidence = copy.copy(self)  # the counts stay the map's
        evidence.floor_of, evidence.mixed = dict(self.floor_of), set(self.mixed)
        for key, stats in changed.items():
            evidence.floor_of.pop(key, None)
            evidence.mixed.discard(key)
            if stats is not None and stats.purity >= self.min_purity:
                evidence.floor_of[key] = (stats.floor, stats.purity)
            elif stats is not None:
                evidence.mixed.add(key)
        if self.numbering:
            old = [(self.counts.rows[r][0], self.counts.rows[r][2]) for r in {*rows, *replaced}]
            new = [(self.counts.rows[r][0], self.counts.keys(t)) for r, t in replaced.items() if r not in rows]
            evidence.offsets = self.offsets - _numbering(old, self._split) + _numbering(new, self._split)
            evidence.rules = _rules(evidence.offsets, self.min_purity)
        return evidence

    def _points_to(self, fragment: str) -> list[tuple[int, float]]:
        """The (floor, weight) ``fragment`` points to: as a floor sign, the floor it names (in each
        building; a bare number also the basement of that number, when ``mirrored``); else the one floor
        the map learned; else by a numbering rule its number's floor in each building that follows one
        (none: it tells nothing)."""
        if self.signs > 0 and (level := floor_sign(fragment)) is not None:
            floors = self._numbered(level)
            if floors and self.mirrored and level > 0 and bare_number(fragment):
                floors += self._numbered(-level)
            if floors:
                return [(floor, self.signs) for floor in floors]
        if fragment in self.floor_of:
            return [self.floor_of[fragment]]
        if fragment in self.mixed:
            return []
        if not self.rules or not (match := _HUNDREDS.match(fragment)):
            return []
        pointed = []
        for building, (offset, share) in self.rules.items():
            pointed += [(floor, share) for floor in self._numbered(int(match[1]) + offset, (building,))]
        return pointed

    def _numbered(self, level: int, buildings: Iterable[object] | None = None) -> list[int]:
        """The map's floors numbered ``level`` in ``buildings`` (None: in any of the map's buildings)."""
        if self._floor_at is None:
            return [level] if level in self.floors else []
        names = {building for building, _ in self._floor_at} if buildings is None else buildings
        return [floor for b in names if (floor := self._floor_at.get((b, level))) in self.floors]

    def tells_floor(self, text: str) -> bool:
        """Whether ``text`` (or a fragment of it) points to a floor of the map."""
        return any(self._points_to(fragment) for fragment in fragments(text))

    def votes(self, query_texts: Sequence[str]) -> dict[int, float]:
        """Per floor, the share of the query's floor-telling fragments that point to it (sums to 1 or 0)."""
        tally: Counter = Counter()
        for text in query_texts:
            for fragment in fragments(text):
                for floor, weight in self._points_to(fragment):
                    tally[floor] += weight
        total = sum(tally.values())
        return {floor: weight / total for floor, weight in tally.items()} if total else {}
