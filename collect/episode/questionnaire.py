"""The post-condition questionnaire (five 1-5 Likert items) and practice time, kept in the session.

Both live in the session manifest (``session.json``, rewritten atomically), beside the episodes
they belong to, with operator, condition, task and wall time, so that the statistics are traced to
the same log as the outcomes.
"""

from __future__ import annotations

from dataclasses import dataclass

from collect.clock import wall_ns
from collect.episode.manager import OutputError, Session


@dataclass(frozen=True)
class Item:
    key: str
    question: str
    low: str  # the anchor of 1
    high: str  # the anchor of 5


ITEMS = (
    Item("mental_demand", "How mentally demanding was the task?", "very low", "very high"),
    Item("physical_demand", "How physically demanding was the task?", "very low", "very high"),
    Item("frustration", "How insecure, discouraged, irritated, stressed or annoyed were you?", "very low", "very high"),
    Item("effort", "How hard did you have to work to accomplish your level of performance?", "very low", "very high"),
    Item(
        "perceived_success", "How successful were you in accomplishing what you were asked to do?", "failure", "perfect"
    ),
)
ITEM_KEYS = tuple(i.key for i in ITEMS)
MODALITIES = ("preview", "no-preview", "other")


class AnswerError(ValueError):
    pass


def check_answer(item: Item, value) -> int:
    """An answer must be an integer 1..5 (a float, bool or string is refused, not rounded)."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, str) and value.strip().isdigit():
            value = int(value.strip())
        else:
            raise AnswerError(f"{item.key}: {value!r} is not an integer 1..5")
    if not 1 <= value <= 5:
        raise AnswerError(f"{item.key}: {value} is outside 1..5 (1 = {item.low}, 5 = {item.high})")
    return value


def check_answers(answers: dict) -> dict[str, int]:
    missing = [k for k in ITEM_KEYS if k not in answers]
    extra = [k for k in answers if k not in ITEM_KEYS]
    if missing or extra:
        raise AnswerError(
            f"answers must have exactly {', '.join(ITEM_KEYS)}"
            + (f"; missing {', '.join(missing)}" if missing else "")
            + (f"; unknown {', '.join(extra)}" if extra else "")
        )
    return {i.key: check_answer(i, answers[i.key]) for i in ITEMS}


def record_questionnaire(session: Session, answers: dict, task: str | None = None, via: str = "terminal") -> dict:
    """Store one questionnaire for the session's operator and condition; returns the entry."""
    clean = check_answers(answers)
    if task is None:
        tasks = sorted({e["task"] for e in session.manifest["episodes"]})
        task = tasks[0] if len(tasks) == 1 else ("+".join(tasks) if tasks else "")
    entry = {
        "operator": session.manifest["operator"],
        "condition": session.manifest["condition"],
        "task": task,
        "answers": clean,
        "wall_ns": wall_ns(),
        "via": via,
    }
    session.manifest.setdefault("questionnaires", []).append(entry)
    session.save()
    return entry


def practice_start(session: Session, operator: str, modality: str) -> dict:
    if modality not in MODALITIES:
        raise OutputError(f"--modality {modality!r}: expected one of {', '.join(MODALITIES)}")
    practice = session.manifest.setdefault("practice", [])
    for p in practice:
        if p["operator"] == operator and p["modality"] == modality and p.get("stop_wall_ns") is None:
            raise OutputError(
                f"practice of {operator} with {modality} is already running (since {p['start_wall_ns']}); stop it first"
            )
    entry = {
        "operator": operator,
        "modality": modality,
        "start_wall_ns": wall_ns(),
        "stop_wall_ns": None,
        "seconds": None,
    }
    practice.append(entry)
    session.save()
    return entry


def practice_stop(session: Session, operator: str, modality: str) -> dict:
    for p in reversed(session.manifest.get("practice", [])):
        if p["operator"] == operator and p["modality"] == modality and p.get("stop_wall_ns") is None:
            p["stop_wall_ns"] = wall_ns()
            p["seconds"] = round((p["stop_wall_ns"] - p["start_wall_ns"]) / 1e9, 3)
            session.save()
            return p
    raise OutputError(f"no running practice of {operator} with {modality}: start it first")


def ask_in_terminal(console, prompt_fn=None) -> dict[str, int]:
    """Ask the five items with their anchors; an answer outside 1..5 is asked again."""
    from rich.prompt import Prompt

    ask = prompt_fn or (lambda text: Prompt.ask(text, console=console))
    out = {}
    for n, item in enumerate(ITEMS, 1):
        while True:
            raw = ask(f"{n}/5 {item.question} [1 = {item.low} .. 5 = {item.high}]")
            try:
                out[item.key] = check_answer(item, raw)
                break
            except AnswerError as exc:
                console.print(f"[red]{exc}[/]")
    return out


def record_practice(
    session: Session, operator: str, modality: str, seconds: float, start_wall_ns: int | None = None
) -> dict:
    """A practice time measured elsewhere (a stopwatch, the fixture generator)."""
    if modality not in MODALITIES:
        raise OutputError(f"modality {modality!r}: expected one of {', '.join(MODALITIES)}")
    if not seconds >= 0:
        raise OutputError(f"practice time {seconds!r}: expected seconds >= 0")
    start = start_wall_ns if start_wall_ns is not None else wall_ns() - int(seconds * 1e9)
    entry = {
        "operator": operator,
        "modality": modality,
        "start_wall_ns": start,
        "stop_wall_ns": start + int(seconds * 1e9),
        "seconds": round(float(seconds), 3),
    }
    session.manifest.setdefault("practice", []).append(entry)
    session.save()
    return entry
