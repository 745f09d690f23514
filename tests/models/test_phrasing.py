"""The parser of free phrasing: the held-out list, the templates, the 422s' contents."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from models.phrasing import (
    FORMS,
    ParsedQuestion,
    QuestionError,
    QuestionKind,
    QuestionType,
    parse_question,
)
from storage.conventions import CATEGORIES

FIXTURE = Path(__file__).parents[1] / "fixtures" / "phrasings.json"
TARGET = 0.95


def _outcome(text: str) -> dict:
    try:
        p = parse_question(text)
    except QuestionError as e:
        return {"error": e.reason, "message": str(e)}
    return {"kind": p.kind.value, "type": p.type.value, "category": p.category,
            "categories": list(p.categories), "room": p.room}  # fmt: skip


def _wanted(item: dict) -> dict:
    if "error" in item:
        return {"error": item["error"]}
    e = item["expect"]
    cats = e.get("categories", [e["category"]] if e["category"] else [])
    return {"kind": e["kind"], "type": e["type"], "category": e["category"], "categories": cats,
            "room": e.get("room")}  # fmt: skip


def test_the_held_out_phrasings_parse_to_the_intended_question() -> None:
    """test that at least 95% of the held-out phrasings parse as intended and the rest get a
    QuestionError (a 422)."""
    items = json.loads(FIXTURE.read_text())["items"]
    assert len(items) >= 200
    failures = []
    for item in items:
        got, want = _outcome(item["text"]), _wanted(item)
        if {k: got.get(k) for k in want} != want:
            failures.append((item["text"], want, got))
    for text, want, got in failures:
        print(f"{text!r}: wanted {want}, got {got}")
    rate = 1 - len(failures) / len(items)
    print(f"{len(items) - len(failures)} of {len(items)} parsed as intended ({rate:.1%})")
    assert rate >= TARGET


@pytest.mark.parametrize("category", CATEGORIES)
@pytest.mark.parametrize("qtype", list(QuestionType))
def test_the_question_engines_templates_parse_as_before(category: str, qtype: QuestionType):
    """test that every template of the question engine parses to its type and category and
    is its own template."""
    when = "" if qtype is QuestionType.SPATIAL else f"{qtype.value} "
    text = f"where did you {when}see the {category.replace('_', ' ')}?"  # as sim.questions
    p = parse_question(text)
    assert (p.kind, p.type, p.category, p.categories, p.room) == (
        QuestionKind.WHERE, qtype, category, (category,), None)  # fmt: skip
    assert p.template() == text


def test_free_phrasing_normalises_to_the_template() -> None:
    """test that free phrasing gives the template the models see, one per object."""
    assert parse_question("where's the couch").template() == "where did you see the sofa?"
    p = parse_question("where did you most recently see the telly and the settee?")
    assert p.kind is QuestionKind.SEVERAL
    assert [p.template(c) for c in p.categories] == [
        "where did you last see the tv?", "where did you last see the sofa?"]  # fmt: skip
    assert parse_question("when did you see the loo?").template() == (
        "where did you last see the toilet?")  # fmt: skip
    assert parse_question("where's the T.V.?").category == "tv"  # letters with dots
    on_wall = parse_question("where did you see the picture on the wall?")
    assert (on_wall.category, on_wall.room) == ("picture", None)  # the wall is no hall


def test_an_unknown_object_is_named_with_the_nearest_categories() -> None:
    """test that an unknown object's error names it and the nearest categories, a related
    word's category first."""
    with pytest.raises(QuestionError, match="'tap'") as e:
        parse_question("where's the tap?")
    assert e.value.reason == "unknown_object" and e.value.nearest[0] == "sink"
    assert e.value.detail["word"] == "tap" and "sink" in str(e.value)
    with pytest.raises(QuestionError, match="'spaceship'") as e:
        parse_question("where did you see the table and the spaceship?")
    assert e.value.reason == "unknown_object"


def test_short_words_are_not_taken_for_typos() -> None:
    """test that a three-letter word is no typo of a known word ('mug' is not 'rug'), while
    a longer one is."""
    with pytest.raises(QuestionError) as e:
        parse_question("where is the mug?")
    assert e.value.word == "mug" and "rug" in e.value.nearest
    assert parse_question("where is the sofz?").category == "sofa"
    assert parse_question("where is the chiar?").category == "chair"  # neighbours swapped
    with pytest.raises(QuestionError):
        parse_question("where is the sfoz?")  # two edits


def test_something_not_about_a_place_lists_the_forms() -> None:
    """test that a sentence that is not a question about a place says the forms understood."""
    for text in ("what is love", "turn on the tv", "how big is the bed?", "where is"):
        with pytest.raises(QuestionError, match="cannot parse") as e:
            parse_question(text)
        assert e.value.reason == "not_a_question"
        assert e.value.detail["forms"] == list(FORMS)


def test_forms_of_one_object_refuse_several() -> None:
    """test that counting several objects at once is refused with reason one_object."""
    with pytest.raises(QuestionError, match="one object at a time") as e:
        parse_question("how many chairs and tables did you see?")
    assert e.value.reason == "one_object"


def test_a_room_question_names_the_room_and_no_template() -> None:
    """test that a room's contents name the room and have no template for the models."""
    p = parse_question("what's in the lounge?")
    assert p == ParsedQuestion(QuestionType.SPATIAL, None, QuestionKind.ROOM_CONTENTS, (),
                               "living_room")  # fmt: skip
    with pytest.raises(QuestionError, match="names no object"):
        p.template()
    assert parse_question("which room is the bath in?").kind is QuestionKind.ROOM_OF
    assert parse_question("where is the bathroom mirror?").room is None  # names the mirror
