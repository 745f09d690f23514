"""The questions people type, parsed onto the questions the models answer.

`parse_question` reads free phrasing about where things are: questions and imperatives
("where's my TV", "show me the bed", "find the kitchen sink", "I can't find the bin"), yes/no
forms ("is there a plant in the house?", "have you seen the sofa?"), "I" and "we" as well as
"you", contractions, articles and plurals, a typo within one edit of a known word (words of
four letters or more, so that "mug" is not taken for "rug"), the words for first and last
("earliest", "the first time", "most recently", "latest") and the everyday British and
American words of `storage.conventions.SYNONYMS` ("settee", "telly", "loo", "cooker", "trash
can"). Besides where-questions (`QuestionKind.WHERE`) it knows counting ("how many chairs did
you see?"), "when did you last see the sofa?", several objects ("the table and the chairs"),
which room an object is in, what a room holds, and a room that narrows a where-question
("the sink in the bathroom").

The models are trained on the question engine's three templates (`sim.questions`), so the
service gives them `ParsedQuestion.template` for each object asked about: the model's input
for "where's the couch" is "where did you see the sofa?". Templates parse as they always did.

A question about an unknown object raises `QuestionError` with reason ``unknown_object``,
naming the word and the nearest categories (by edit distance, and by a few related words:
a tap is near a sink); anything else raises reason ``not_a_question`` listing the forms
understood. Both are ValueErrors; the service answers them with 422.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field
from enum import StrEnum

from storage.conventions import CATEGORIES, ROOM_SYNONYMS, ROOMS, SYNONYMS

__all__ = [
    "FORMS",
    "ObjectWords",
    "ParsedQuestion",
    "QuestionError",
    "QuestionKind",
    "QuestionType",
    "object_words",
    "parse_question",
]


class QuestionType(StrEnum):
    SPATIAL = "spatial"  # where did you see the X? / where is my X?
    FIRST = "first"  # where / when did you first see the X?
    LAST = "last"  # where / when did you last see the X?


class QuestionKind(StrEnum):
    WHERE = "where"  # a mask of the object
    COUNT = "count"  # how many X: the number of instances
    WHEN = "when"  # when did you (first|last) see X: frames and time stamps
    SEVERAL = "several"  # where are X and Y: one mask per object
    ROOM_OF = "room_of"  # which room is X in
    ROOM_CONTENTS = "room_contents"  # what is in the kitchen


FORMS = (
    "where is/are/was the X?", "where did you/I (first|last) see/leave/put the X?",
    "show me / find / locate the X", "is there a X?", "have you seen the X?",
    "how many Xs did you see?", "when did you (first|last) see the X?",
    "where are the X and the Y?", "which room is the X in?", "what is in the kitchen?",
    "where is the X in the bathroom?",
)  # fmt: skip


class QuestionError(ValueError):
    """A question the parser cannot read. ``reason``: ``unknown_object`` (``word`` is the
    unknown object, ``nearest`` the closest categories), ``not_a_question`` or
    ``one_object`` (a form that takes one object given several); ``detail`` is what the
    service puts in its error body."""

    def __init__(
        self, message: str, reason: str = "not_a_question", word: str | None = None,
        nearest: tuple[str, ...] = (),
    ) -> None:  # fmt: skip
        super().__init__(message)
        self.reason, self.word, self.nearest = reason, word, nearest
        self.detail: dict = {"reason": reason}
        if word is not None:
            self.detail |= {"word": word, "nearest": list(nearest)}
        if reason == "not_a_question":
            self.detail["forms"] = list(FORMS)


@dataclass(frozen=True)
class ParsedQuestion:
    """What a question asks: ``type`` and ``category`` as the templates have them (the first
    object's category; None when the question names none, as "what is in the kitchen?"),
    ``kind``, every object's category in order (``categories``) and the room named (``room``,
    one of `storage.conventions.ROOMS`, or None)."""

    type: QuestionType
    category: str | None
    kind: QuestionKind = QuestionKind.WHERE
    categories: tuple[str, ...] = field(default=())
    room: str | None = None

    def __post_init__(self) -> None:
        if not self.categories and self.category is not None:
            object.__setattr__(self, "categories", (self.category,))

    def template(self, category: str | None = None) -> str:
        """The question engine's template (`sim.questions`) for ``category`` (default: the
        first object) with this question's type: the text the models see."""
        cat = category or self.category
        if cat is None:
            raise QuestionError("a question about a room names no object to answer with a mask")
        when = "" if self.type is QuestionType.SPATIAL else f"{self.type.value} "
        return f"where did you {when}see the {cat.replace('_', ' ')}?"


# -- words ----------------------------------------------------------------------------------
def _wordlist(words: str) -> tuple[str, ...]:
    return tuple(words.split())


_CONTRACTIONS = (
    (r"\bcan't\b", "cannot"), (r"\bwon't\b", "will not"), (r"n't\b", " not"),
    (r"'re\b", " are"), (r"'ve\b", " have"), (r"'ll\b", " will"), (r"\bi'm\b", "i am"),
    (r"'d\b", " did"), (r"'s\b", " is"),
)  # fmt: skip
_DETERMINERS = frozenset(
    _wordlist(
        "the a an my our your his her their any some all both this that these those every each"
    )
)
_FIRST = ("first", "earliest", "initially", "originally")
_LAST = ("last", "latest", "recently", "recent", "finally", "final", "lately")
# every other word the forms use, "where" before "were" and "when" (a typo's tie goes to the
# earlier word)
_FRAME = _wordlist(
    "where when what which how many much count number of show find locate point highlight tell "
    "know idea looking look search for help can could would will should you i we me us my "
    "the a an some any all both every each and or is are was were be been did do does have "
    "has had there see saw seen spot spotted notice noticed found leave left put keep kept pass "
    "passed walk walked past by time times ago long at in on inside within this that these "
    "those it its them they located location exactly so ok okay hey please just again then "
    "total house home flat apartment anywhere room rooms furniture things thing objects object "
    "everything anything stuff contains contain containing with not cannot am remember tour "
    "during whole entire to out up from here also our your most "
    # where things stand, so that "on the wall" is no typo of "in the hall"
    "wall walls floor corner side top bottom near next beside behind under over left right"
)
# unknown words that are close to a category in meaning, for the 422's suggestions
_RELATED = {
    "tap": "sink", "taps": "sink", "faucet": "sink", "microwave": "oven", "freezer": "fridge",
    "dishwasher": "washing_machine", "dryer": "washing_machine", "kettle": "counter",
    "curtain": "window", "curtains": "window", "blind": "window", "blinds": "window",
    "remote": "tv", "keyboard": "computer", "mouse": "computer", "blanket": "bed",
    "duvet": "bed", "towel": "bathtub", "vase": "plant", "bookshelf": "shelving",
}  # fmt: skip


def _plurals(phrase: str) -> list[str]:
    """Regular plurals of a phrase's last word ("trash can" -> "trash cans")."""
    *head, last = phrase.split()
    if last.endswith(("s", "sh", "ch", "x", "z")):
        forms = [last + "es"]
    elif last.endswith("y") and last[-2:-1] not in "aeiou":
        forms = [last[:-1] + "ies"]
    else:
        forms = [last + "s"]
    return [" ".join([*head, f]) for f in forms]


def _table(names: tuple[str, ...], synonyms: dict[str, str]) -> dict[str, str]:
    """Phrase -> name: each name (underscores as spaces), each synonym, and their plurals
    where these are not words of their own."""
    out: dict[str, str] = {}
    for n in names:
        out[n.replace("_", " ")] = n
    for w, n in synonyms.items():
        if n in names:
            out.setdefault(w, n)
    for w, n in list(out.items()):
        for p in _plurals(w):
            out.setdefault(p, n)
    return out


@dataclass(frozen=True)
class ObjectWords:
    """The parser's word tables: object phrase -> category, room phrase -> room, and the
    single words a typo may stand for (objects first, then rooms, then the forms' words)."""

    objects: dict[str, str]
    rooms: dict[str, str]
    known: tuple[str, ...]

    @property
    def longest(self) -> int:
        return max(len(p.split()) for p in (*self.objects, *self.rooms))


@functools.cache
def object_words() -> ObjectWords:
    """The word tables built from `storage.conventions` (once)."""
    objects = _table(CATEGORIES, SYNONYMS)
    rooms = _table(ROOMS, ROOM_SYNONYMS)
    # a word of a longer phrase only ("book" of "book shelf") is no known word alone
    words = [p for p in (*objects, *rooms) if " " not in p]
    known = tuple(dict.fromkeys([*words, *_FIRST, *_LAST, *_FRAME]))
    return ObjectWords(objects, rooms, known)


def _one_edit(a: str, b: str) -> bool:
    """Whether ``a`` != ``b`` are one insertion, deletion, substitution or swap of
    neighbours apart."""
    la, lb = len(a), len(b)
    if abs(la - lb) > 1:
        return False
    i = 0
    while i < min(la, lb) and a[i] == b[i]:
        i += 1
    if la == lb:
        return a[i + 1 :] == b[i + 1 :] or (
            i + 1 < la and a[i] == b[i + 1] and a[i + 1] == b[i] and a[i + 2 :] == b[i + 2 :]
        )
    return a[i + 1 :] == b[i:] if la > lb else a[i:] == b[i + 1 :]


def _distance(a: str, b: str) -> int:
    """Edit distance with swaps of neighbours (optimal string alignment)."""
    d = [[i + j if i * j == 0 else 0 for j in range(len(b) + 1)] for i in range(len(a) + 1)]
    for i in range(1, len(a) + 1):
        for j in range(1, len(b) + 1):
            cost = a[i - 1] != b[j - 1]
            d[i][j] = min(d[i - 1][j] + 1, d[i][j - 1] + 1, d[i - 1][j - 1] + cost)
            if i > 1 and j > 1 and a[i - 1] == b[j - 2] and a[i - 2] == b[j - 1]:
                d[i][j] = min(d[i][j], d[i - 2][j - 2] + 1)
    return d[-1][-1]


def _words(text: str) -> list[str]:
    """Lower-case words with contractions spelled out ("where's" -> "where is")."""
    s = text.lower().replace("\u2019", "'").replace("`", "'")
    s = re.sub(r"\b[a-z](?:\.[a-z])+\b\.?", lambda m: m.group(0).replace(".", ""), s)  # t.v.
    for pattern, repl in _CONTRACTIONS:
        s = re.sub(pattern, repl, s)
    return re.findall(r"[a-z]+", s)


def _correct(word: str, w: ObjectWords, known: frozenset[str]) -> str:
    if word in known or len(word) < 3:
        return word
    for cand in w.known:
        if len(cand) >= 4 and _one_edit(word, cand):
            return cand
    return word


_OBJ, _ROOM = "\x00obj", "\x00room"


def _tag(
    words: list[str], w: ObjectWords, what_in: list[str | None] | None = None
) -> tuple[list[str], list[str | None]]:
    """Object and room phrases (longest first) replaced by markers: (tokens, what each marker
    stands for: a category, a room, or None for a plain word). ``words`` may hold markers
    already (``what_in`` says what they stand for). Objects next to each other are one, named
    by the last ("the sofa cushion": a cushion)."""
    what_in = what_in or [None] * len(words)
    toks: list[str] = []
    what: list[str | None] = []
    i = 0
    while i < len(words):
        n = 1
        if words[i] in (_OBJ, _ROOM):
            toks.append(words[i])
            what.append(what_in[i])
        else:
            for n in range(min(w.longest, len(words) - i), 0, -1):
                phrase = " ".join(words[i : i + n])
                if phrase in w.objects:
                    toks.append(_OBJ)
                    what.append(w.objects[phrase])
                    break
                if phrase in w.rooms:
                    toks.append(_ROOM)
                    what.append(w.rooms[phrase])
                    break
            else:
                toks.append(words[i])
                what.append(None)
                n = 1
        if len(toks) > 1 and toks[-1] == toks[-2] == _OBJ:
            del toks[-2], what[-2]
        i += n
    return toks, what


def _nearest(word: str, w: ObjectWords, k: int = 3) -> tuple[str, ...]:
    """The ``k`` categories nearest to an unknown word: a related category first, then by
    the edit distance of their words."""
    out = [_RELATED[word]] if word in _RELATED else []
    for _, cat in sorted((_distance(word, p), c) for p, c in w.objects.items()):
        if cat not in out:
            out.append(cat)
        if len(out) >= k:
            break
    return tuple(out)


_WHERE = re.compile(
    r"\b(where|show|find|locate|highlight|point (to|out|at)|look(ing)? for|search for)\b"
    r"|^(is|are|was|were) there\b"
    r"|^(did|have|had|do|can|could) (you|i|we) (see|seen|notice|noticed|spot|spotted|pass"
    r"|passed|have|find|found|remember)\b"
)  # fmt: skip
_COUNT = re.compile(r"\bhow many\b|^count\b|\bnumber of\b")
_ROOM_OF = re.compile(r"\b(which|what) rooms?\b")
_WHEN = re.compile(r"^when\b|\bwhen (did|was|were|do|have|had)\b|\bwhat time\b|\bhow long ago\b")
_ROOM_CONTENTS = re.compile(r"^(what|which)\b|\b(everything|anything)\b")
_FILLERS_AT_START = frozenset(_wordlist("hey ok okay so and please well um then"))


def _skeleton(toks: list[str]) -> str:
    start = 0
    while start < len(toks) and toks[start] in _FILLERS_AT_START:
        start += 1
    return " ".join("OBJ" if t == _OBJ else "ROOM" if t == _ROOM else t for t in toks[start:])


def _kind(sk: str, has_obj: bool, has_room: bool) -> QuestionKind | None:
    first = sk.split(" ", 1)[0] if sk else ""
    if first in ("why", "who", "whose", "whom"):
        return None
    if _COUNT.search(sk):
        return QuestionKind.COUNT
    if _ROOM_OF.search(sk):
        return QuestionKind.ROOM_OF
    if _WHEN.search(sk):
        return QuestionKind.WHEN
    if has_room and not has_obj and _ROOM_CONTENTS.search(sk):
        return QuestionKind.ROOM_CONTENTS
    if first in ("how", "what"):
        return None
    if _WHERE.search(sk):
        return QuestionKind.WHERE
    if has_obj and set(sk.split()) <= _DETERMINERS | {"OBJ", "and", "or"}:
        return QuestionKind.WHERE  # the object alone: "sofa?"
    return None


def _unknown_object(toks: list[str], known: frozenset[str]) -> str | None:
    """The unknown words of the first noun phrase (a determiner, then words) that names no
    known object: "the spaceship" in "the table and the spaceship"."""
    i = 0
    while i < len(toks):
        if toks[i] in _DETERMINERS:
            j = i + 1
            unknown: list[str] = []
            while (
                j < len(toks)
                and toks[j] not in _DETERMINERS
                and (
                    toks[j] == _OBJ
                or (toks[j] not in known and toks[j] != _ROOM)
                or toks[j] in _FIRST + _LAST + ("most",)
                )
            ):
                if toks[j] == _OBJ:
                    unknown = []
                    break
                if toks[j] not in known:
                    unknown.append(toks[j])
                j += 1
            else:
                if unknown:
                    return " ".join(unknown)
            i = j if j > i + 1 else i + 1
            continue
        i += 1
    return None


def _not_a_question(text: str, why: str = "") -> QuestionError:
    return QuestionError(
        f"cannot parse {text!r} as a question about where something is{why}; understood are: "
        + "; ".join(FORMS)
    )


@functools.lru_cache(maxsize=4096)
def parse_question(text: str) -> ParsedQuestion:
    """What a question asks (see the module docstring); raises `QuestionError` (a
    ValueError) naming the unknown object or the forms understood."""
    w = object_words()
    known = frozenset(w.known)
    toks, what = _tag(_words(text), w)  # phrases first: "tv set" is no "tv seat"
    toks, what = _tag([t if c else _correct(t, w, known) for t, c in zip(toks, what, strict=True)],
                      w, what)  # fmt: skip
    words = [t for t in toks if t not in (_OBJ, _ROOM)]
    cats = list(dict.fromkeys(c for t, c in zip(toks, what, strict=True) if t == _OBJ and c))
    rooms = [c for t, c in zip(toks, what, strict=True) if t == _ROOM and c]
    kind = _kind(_skeleton(toks), bool(cats), bool(rooms))
    if kind is None:
        raise _not_a_question(text)
    missing = _unknown_object(toks, known)
    if missing is None and not cats and kind is not QuestionKind.ROOM_CONTENTS:
        rest = [t for t in toks if t not in known and t not in (_OBJ, _ROOM)]
        missing = rest[-1] if rest else None
    if missing is not None:
        near = _nearest(missing.split()[-1], w)
        raise QuestionError(
            f"unknown object {missing!r} in {text!r}; nearest known categories: "
            f"{', '.join(near)} (all: {', '.join(CATEGORIES)}; their other words are in "
            "storage.conventions.SYNONYMS)", reason="unknown_object", word=missing, nearest=near,
        )  # fmt: skip
    if not cats and kind is not QuestionKind.ROOM_CONTENTS:
        raise _not_a_question(text, " (it names no object)")
    qtype = _question_type(words, text)
    if kind is QuestionKind.WHEN and qtype is QuestionType.SPATIAL:
        qtype = QuestionType.LAST  # "when did you see the X" asks for the latest sighting
    room = _room_of_phrase(toks, what, text) if kind is not QuestionKind.ROOM_OF else None
    if kind is QuestionKind.ROOM_CONTENTS:
        if room is None:
            raise _not_a_question(text, " (which room?)")
        return ParsedQuestion(QuestionType.SPATIAL, None, kind, (), room)
    if len(cats) > 1:
        if kind is not QuestionKind.WHERE:
            raise QuestionError(
                f"{text!r} asks '{kind.value}' of {len(cats)} objects ({', '.join(cats)}); "
                "ask it of one object at a time", reason="one_object",
            )  # fmt: skip
        kind = QuestionKind.SEVERAL
    return ParsedQuestion(qtype, cats[0], kind, tuple(cats), room)


def _question_type(words: list[str], text: str) -> QuestionType:
    first = any(x in _FIRST for x in words)
    last = any(x in _LAST for x in words)
    if first and last:
        raise _not_a_question(text, " (it asks for both the first and the last sighting)")
    return QuestionType.FIRST if first else QuestionType.LAST if last else QuestionType.SPATIAL


def _room_of_phrase(toks: list[str], what: list[str | None], text: str) -> str | None:
    """The room of "in (the) ROOM"; a room word before an object ("the kitchen table") only
    names the object."""
    found: list[str] = []
    for i, t in enumerate(toks):
        if t != _ROOM:
            continue
        j = i - 1
        while j >= 0 and toks[j] in _DETERMINERS:
            j -= 1
        if (j >= 0 and toks[j] in ("in", "inside", "within", "from", "of")) or not (
            i + 1 < len(toks) and toks[i + 1] == _OBJ
        ):
            found.append(what[i])  # type: ignore[arg-type]
    rooms = list(dict.fromkeys(found))
    if len(rooms) > 1:
        raise _not_a_question(text, f" (it names {len(rooms)} rooms: {', '.join(rooms)})")
    return rooms[0] if rooms else None
