"""G_template: error reflections R_e from templates (Sentinel-VLA appendix A.3).

Several templates per error type and sub-case, filled with the object, the subtask and (for
pose errors) the direction of the offset. Text is lowercase words, commas and full stops, and
never contains the thought section keywords of `envs.thoughts` ('plan :', 'now :', 'reflect :').
Directions are from the robot's point of view (it stands at -x looking along +x, so +y is its
left): +x "beyond", -x "short of", +y "to the left of", -y "to the right of".
"""
from __future__ import annotations

import math
import re
from collections.abc import Sequence

import numpy as np

__all__ = ["TEMPLATES", "direction_phrase", "distance_words", "reflection"]

TEMPLATES: dict[str, tuple[str, ...]] = {
    # the gripper should have closed at w_j and stayed open
    "gripper_close": (
        "when executing {subtask}, the gripper should close on the {object} once it is in position, "
        "instead of staying open.",
        "the fingers never closed around the {object}, so {subtask} failed. i should lift clear and "
        "close the gripper on it.",
        "the gripper is still open at the {object}. {subtask} needs it closed before i move on.",
        "i did not grasp the {object} during {subtask}. back off, return to it and close the gripper.",
    ),
    # the gripper should have opened at w_j and stayed closed
    "gripper_release": (
        "when executing {subtask}, the gripper should be released when the {object} reaches the "
        "appropriate position, instead of continuing to move while holding it.",
        "the gripper is still holding the {object} after {subtask}. it should open once the {object} "
        "rests in place.",
        "i forgot to open the gripper during {subtask}. back off and release the {object} in place.",
        "the {object} is still grasped, so {subtask} did not happen. open the gripper at the right spot.",
    ),
    "pose": (
        "the gripper ended up about {distance} {direction} the {reference} during {subtask}. move back "
        "and correct the position.",
        "when executing {subtask}, the gripper should be aligned with the {reference}, but it is "
        "{direction} it.",
        "my position is off by about {distance}, {direction} the {reference}. i need to back off and "
        "retry {subtask}.",
        "i missed the {reference} during {subtask}, the gripper is {direction} it. correct the offset "
        "before continuing.",
    ),
    "semantic": (
        "i went to the {wrong} instead of the {object}. the task is about the {object}, so move to it.",
        "when executing {subtask}, the gripper should approach the {object}, not the {wrong}.",
        "this is the {wrong}, not the {object}. go back to the {object} and retry {subtask}.",
        "i confused the {wrong} with the {object}. {subtask} must target the {object}.",
    ),
}
"""Template key -> templates. Keys: gripper_close, gripper_release, pose, semantic."""
_FORBIDDEN = re.compile(r"\b(plan|now|reflect)\s*:")
_NUMBERS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")


def direction_phrase(delta: Sequence[float]) -> str:
    """Where an xy offset puts the gripper relative to its reference ('beyond and to the left of')."""
    dx, dy = float(delta[0]), float(delta[1])
    along = "beyond" if dx > 0 else "short of"
    side = "to the left of" if dy > 0 else "to the right of"
    ax, ay = abs(dx), abs(dy)
    if ax >= 2 * ay:
        return along
    if ay >= 2 * ax:
        return side
    return f"{along} and {side}"


def distance_words(delta: Sequence[float]) -> str:
    """The offset's length in whole centimetres, in words ('four centimetres')."""
    cm = round(100 * math.sqrt(sum(float(d) ** 2 for d in delta)))
    word = _NUMBERS[cm] if cm < len(_NUMBERS) else "over ten"
    return f"{word} centimetre" if cm == 1 else f"{word} centimetres"


def reflection(
    rng: np.random.Generator, error: str, subtask: str, obj: str, *, gripper_case: str | None = None,
    delta: Sequence[float] | None = None, reference: str | None = None, wrong: str | None = None,
) -> str:
    """One reflection for an injected error, the template drawn from `rng`.

    gripper: `gripper_case` 'close' (suppressed grasp) or 'release' (suppressed release);
    pose: `delta` (the translation) and `reference` (what the waypoint aimed at);
    semantic: `wrong` (the object it went to instead of `obj`)."""
    if error == "gripper":
        if gripper_case not in ("close", "release"):
            raise ValueError(f"gripper_case must be 'close' or 'release', got {gripper_case!r}")
        key, fill = f"gripper_{gripper_case}", {}
    elif error == "pose":
        if delta is None or reference is None:
            raise ValueError("a pose reflection needs delta and reference")
        key, fill = "pose", {"direction": direction_phrase(delta), "distance": distance_words(delta),
                             "reference": reference}
    elif error == "semantic":
        if wrong is None:
            raise ValueError("a semantic reflection needs the wrong object")
        key, fill = "semantic", {"wrong": wrong}
    else:
        raise ValueError(f"unknown error type {error!r}; valid: gripper, pose, semantic")
    templates = TEMPLATES[key]
    text = templates[int(rng.integers(len(templates)))].format(subtask=subtask, object=obj, **fill)
    text = " ".join(text.lower().split())
    if _FORBIDDEN.search(text):
        raise ValueError(f"reflection contains a thought section keyword: {text!r}")
    return text
