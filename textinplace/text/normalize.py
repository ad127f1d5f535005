"""Text normalisation before matching: case, spaces, punctuation, and common OCR digit confusions."""

from __future__ import annotations

import re

_CONFUSIONS = str.maketrans(
    {
        "O": "0",
        "o": "0",
        "D": "0",
        "Q": "0",
        "I": "1",
        "l": "1",
        "i": "1",
        "|": "1",
        "S": "5",
        "s": "5",
        "B": "8",
        "Z": "2",
        "z": "2",
    }
)
_PUNCTUATION = re.compile(r"[^\w]+", re.UNICODE)
EDGE_PUNCTUATION = "!?.:,*\"()·[]/'"  # what the ICDAR (RRC) protocol lets a ground-truth word lose at its ends
_NUMBER_LIKE = re.compile(r"^(?=.*\d)[\w]+$")


def fix_digit_confusions(token: str) -> str:
    """Read O/I/l/S/B/Z as 0/1/1/5/8/2 in a token that is mostly digits ("4O1" -> "401").

    A token qualifies when more than half of its characters are digits, so
    "B2" (a basement label) and "EXIT" stay as they are while "4O1" and "5l2" are fixed.
    """
    digits = sum(c.isdigit() for c in token)
    if digits * 2 <= len(token) or not _NUMBER_LIKE.match(token):
        return token
    return token.translate(_CONFUSIONS)


def normalize_text(text: str, fix_confusions: bool = False) -> str:
    """Upper-case, punctuation and spaces dropped; optionally :func:`fix_digit_confusions` per token.

    Examples: "Room 4O1." -> "ROOM401" (with fixes), "Fire-Hydrant" -> "FIREHYDRANT".
    """
    tokens = [t for t in _PUNCTUATION.split(text) if t]
    if fix_confusions:
        tokens = [fix_digit_confusions(t) for t in tokens]
    return "".join(tokens).upper().replace("_", "")


def trim_edge_punctuation(text: str) -> str:
    """``text`` without spaces and :data:`EDGE_PUNCTUATION` at its ends: "Shops," -> "Shops", "(EXIT)" -> "EXIT"."""
    return text.strip().strip(EDGE_PUNCTUATION).strip()
