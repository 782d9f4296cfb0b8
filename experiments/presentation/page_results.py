"""What the session page may post: the one check of the ``browser`` backend's ``api/done`` body.

The page (``static/impep.js``) posts ``{"seq": N, "result": {...}}`` after each step. The server
runs :func:`parse_post` on the body before anything is handed to the runner, so a body that the
page did not write (a list, ``null``, a string where a time belongs, ``NaN``/``Infinity``, a
number that overflows a float, JSON nested a thousand levels deep) is answered 400 with one line
and changes nothing that is recorded. The result's shape per step kind:

``trial``
    ``onset_ms`` (a page time, required: a number of at most :data:`MAX_TIME_MS` in size);
    ``fixation_onset_ms``, ``end_ms`` (a page time or null); ``raf_ms`` (page times, may be
    empty); ``keys`` (``[t_ms, code, down, repeat]`` each: a page time, a string of at most 64
    characters, two 0/1 flags);
    ``focus`` (``[t_ms, focused]``); ``frames_shown`` (integers); ``late_frames`` (an integer
    >= 0); ``audio`` (an object or null whose ``onset_offset_ms`` and ``onset_ms``, when given,
    are page times); ``trial`` (the step's trial number); ``client`` (a string).
``calibrate``
    ``raf_ms``: at least 6 page times (ms) that never go back, with a positive median
    interval (the refresh period the backend measures); the display
    measurements (``canvas_device_px`` etc.) are optional.
``text``, ``rest``
    ``key_ms`` (a page time, optional) and ``audio``.

Every result is an object nested at most :data:`MAX_DEPTH` levels.
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Mapping
from typing import Any

from impep.models.errors import DataError

__all__ = ["MAX_DEPTH", "MAX_TIME_MS", "check_page_result", "parse_post"]

#: How deeply a posted result may nest objects and lists (the page's own nest 3 levels).
MAX_DEPTH = 8
#: The largest page time accepted, ms (``performance.now()`` counts from the page's load: 1e12 ms
#: is 31 years; larger values would overflow the runner's arithmetic).
MAX_TIME_MS = 1e12
_MAX_KEY_CODE = 64
_MIN_CALIBRATION_FRAMES = 6


def parse_post(body: bytes, kind: str | None, *,
               trial: int | None = None) -> tuple[int, dict[str, Any]]:
    """The step number and the checked result of an ``api/done`` body.

    Parameters
    ----------
    body : bytes
        The request body (UTF-8 JSON).
    kind : str or None
        The kind of the step the page is answering (``trial``, ``calibrate``, ``text``,
        ``rest``); None checks only the envelope.
    trial : int, optional
        The trial number of a ``trial`` step.

    Returns
    -------
    seq : int
        The step's sequence number (>= 1).
    result : dict
        The result, unchanged.

    Raises
    ------
    DataError
        With a one-line reason, for anything the page would not have sent.

    Examples
    --------
    >>> parse_post(b'{"seq": 2, "result": {"key_ms": 5.0}}', "text")
    (2, {'key_ms': 5.0})
    >>> parse_post(b'{"seq": 2, "result": {"onset_ms": Infinity}}', "trial")
    Traceback (most recent call last):
    ...
    impep.models.errors.DataError: not JSON: Infinity is not a JSON number
    """
    message = _load_json(body)
    if not isinstance(message, dict):
        raise DataError(f"the body must be a JSON object, got {_type_name(message)}")
    seq = message.get("seq")
    if not _is_int(seq) or seq < 1:
        raise DataError(f"seq must be an integer >= 1, got {_short(seq)}")
    if "result" not in message:
        raise DataError("the body has no result")
    result = message["result"]
    if kind is not None:
        check_page_result(kind, result, trial=trial)
    elif not isinstance(result, dict):
        raise DataError(f"result must be a JSON object, got {_type_name(result)}")
    return seq, result


def check_page_result(kind: str, result: Any, *, trial: int | None = None) -> None:
    """Check a step result posted by the page against the shape of its step ``kind``.

    Parameters
    ----------
    kind : str
        The step's kind (module docstring); another kind checks only that ``result`` is a
        shallow object.
    result : object
        The decoded ``result`` member of the post.
    trial : int, optional
        The trial number a ``trial`` result must carry (when it carries one).

    Raises
    ------
    DataError
        With a one-line reason naming the field.
    """
    if not isinstance(result, dict):
        raise DataError(f"result must be a JSON object, got {_type_name(result)}")
    _check_depth(result)
    if "audio" in result and result["audio"] is not None:
        _check_audio(result["audio"])
    if kind == "trial":
        _check_trial(result, trial)
    elif kind == "calibrate":
        _check_calibration(result)
    elif kind in ("text", "rest"):
        _optional_number(result, "key_ms")


# --------------------------------------------------------------------------------------------


class _Constant(ValueError):
    """NaN or Infinity in the body (not JSON numbers)."""


def _reject_constant(name: str) -> float:
    raise _Constant(f"{name} is not a JSON number")


def _load_json(body: bytes) -> Any:
    try:
        return json.loads(body, parse_constant=_reject_constant)
    except _Constant as exc:
        raise DataError(f"not JSON: {exc}") from None
    except RecursionError:
        raise DataError("not JSON the page writes: nested too deeply") from None
    except (ValueError, TypeError) as exc:  # UnicodeDecodeError and JSONDecodeError included
        raise DataError(f"not JSON: {str(exc).splitlines()[0][:120]}") from None


def _check_trial(result: Mapping[str, Any], trial: int | None) -> None:
    _number(result, "onset_ms")
    for name in ("fixation_onset_ms", "end_ms"):
        _optional_number(result, name)
    _numbers(result.get("raf_ms", []), "raf_ms")
    for index, key in enumerate(_list(result.get("keys", []), "keys")):
        where = f"keys[{index}]"
        if not isinstance(key, list) or len(key) != 4:
            raise DataError(f"{where} must be [t_ms, code, down, repeat], got {_short(key)}")
        _page_time(key[0], f"{where}[0]")
        if not isinstance(key[1], str) or not 0 < len(key[1]) <= _MAX_KEY_CODE:
            raise DataError(f"{where}[1] must be a key code (a string of 1 to {_MAX_KEY_CODE} "
                            f"characters), got {_short(key[1])}")
        _flag(key[2], f"{where}[2]")
        _flag(key[3], f"{where}[3]")
    for index, change in enumerate(_list(result.get("focus", []), "focus")):
        where = f"focus[{index}]"
        if not isinstance(change, list) or len(change) != 2:
            raise DataError(f"{where} must be [t_ms, focused], got {_short(change)}")
        _page_time(change[0], f"{where}[0]")
        _flag(change[1], f"{where}[1]")
    for index, frame in enumerate(_list(result.get("frames_shown", []), "frames_shown")):
        if not _is_int(frame):
            raise DataError(f"frames_shown[{index}] must be an integer, got {_short(frame)}")
    late = result.get("late_frames", 0)
    if late is not None and (not _is_int(late) or late < 0):
        raise DataError(f"late_frames must be an integer >= 0, got {_short(late)}")
    posted = result.get("trial")
    if posted is not None and (not _is_int(posted) or (trial is not None and posted != trial)):
        raise DataError(f"the result is for trial {_short(posted)}, the step is trial {trial}")
    client = result.get("client")
    if client is not None and not isinstance(client, str):
        raise DataError(f"client must be a string, got {_short(client)}")


def _check_calibration(result: Mapping[str, Any]) -> None:
    if "raf_ms" not in result:
        raise DataError("the calibration has no raf_ms (the page's frame times)")
    times = _numbers(result["raf_ms"], "raf_ms")
    if len(times) < _MIN_CALIBRATION_FRAMES:
        raise DataError(f"the calibration needs at least {_MIN_CALIBRATION_FRAMES} frame times, "
                        f"got {len(times)}")
    intervals = [b - a for a, b in zip(times, times[1:], strict=False)]
    if min(intervals) < 0 or statistics.median(intervals) <= 0:
        raise DataError("the calibration's frame times (raf_ms) must never go back, and most "
                        "must advance (a browser may stamp two frames alike, not most)")


def _check_audio(audio: Any) -> None:
    if not isinstance(audio, dict):
        raise DataError(f"audio must be a JSON object or null, got {_type_name(audio)}")
    for name in ("onset_offset_ms", "onset_ms"):
        _optional_number(audio, name, prefix="audio.")


def _check_depth(value: Any) -> None:
    """Refuse objects/lists nested deeper than :data:`MAX_DEPTH` (iteratively: no recursion)."""
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = item.values() if isinstance(item, dict) else item if isinstance(
            item, list) else ()
        for child in children:
            if isinstance(child, dict | list):
                if depth + 1 > MAX_DEPTH:
                    raise DataError(f"the result nests deeper than {MAX_DEPTH} levels")
                stack.append((child, depth + 1))


def _list(value: Any, name: str) -> list[Any]:
    if not isinstance(value, list):
        raise DataError(f"{name} must be a list, got {_type_name(value)}")
    return value


def _numbers(value: Any, name: str) -> list[float]:
    return [_page_time(item, f"{name}[{index}]") for index, item in enumerate(_list(value, name))]


def _number(result: Mapping[str, Any], name: str, prefix: str = "") -> float:
    if name not in result:
        raise DataError(f"{prefix}{name} is missing")
    return _page_time(result[name], prefix + name)


def _optional_number(result: Mapping[str, Any], name: str, prefix: str = "") -> None:
    if result.get(name) is not None:
        _page_time(result[name], prefix + name)


def _page_time(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DataError(f"{name} must be a number, got {_short(value)}")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number):
        raise DataError(f"{name} must be a finite number, got {_short(value)}")
    if abs(number) > MAX_TIME_MS:
        raise DataError(f"{name} must be a page time of at most {MAX_TIME_MS:g} ms in size, "
                        f"got {_short(value)}")
    return number


def _flag(value: Any, name: str) -> None:
    if not (isinstance(value, bool) or (isinstance(value, int) and value in (0, 1))):
        raise DataError(f"{name} must be 0 or 1, got {_short(value)}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _type_name(value: Any) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
             int: "a number", float: "a number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def _short(value: Any) -> str:
    """A value in at most 40 characters, for a one-line reason."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**30:
        return "a number too large for a float"
    text = json.dumps(value)[:41] if isinstance(value, str | int | float | type(None)) \
        else _type_name(value)
    return text if len(text) <= 40 else text[:39] + "..."
