"""The one parser of the ``fbmpc`` list options: ``--controllers``, ``--robots``, ``--tilts``,
``--seeds`` (``study``, ``train``) and ``--eval-tilts`` (``train``).

Every list option is split the same way, and each form has one meaning in every command:

* a list is comma-separated items, spaces around an item ignored: ``6,4,-2``, ``panda, ur5``;
  an empty item (``1,,2``, ``5,`` or ``,5``) or an empty option (``''``) is refused, and so is
  an item given twice;
* a **count** ``N`` (a bare integer, no comma) means the seeds ``0..N-1``; counts exist only
  for seeds, the one option whose items are ids from 0;
* a **range** ``A-B`` means the seeds ``A..B``, both included (``A <= B``), and mixes with
  single seeds in a list: ``0-4,9``; ranges too exist only for seeds (in a list of angles,
  ``-2`` is a negative number). A single seed ``S`` is the range ``S-S``.

So ``--seeds 10`` is ten seeds (0-9) for ``study`` and for ``train``, ``--seeds 3-3`` the seed
3 alone, ``--tilts 4`` the one tilt 4°. Each function raises a :class:`ValueError` naming the
option, the form it expects and what it got.
"""

from __future__ import annotations

from typing import Callable, Iterable

__all__ = ["NAMES_FORM", "NUMBERS_FORM", "SEEDS_FORM", "parse_names", "parse_numbers",
           "parse_seeds", "split_items"]

NAMES_FORM = "comma-separated names like a,b"
"""What a list of names looks like (for messages and help texts)."""
NUMBERS_FORM = "comma-separated numbers like 6,4,-2"
"""What a list of numbers looks like."""
SEEDS_FORM = ("a count N (the seeds 0..N-1) or comma-separated seeds and inclusive ranges like "
              "0,3,7 or 0-4,9 (ints >= 0)")
"""What a list of seeds looks like."""


def split_items(option: str, text: str, form: str) -> list[str]:
    """The items of ``text``, split at commas and stripped.

    :param option: the option's name, e.g. ``"--tilts"``.
    :param form: what the option takes, for the message.
    :raises ValueError: for an empty ``text`` or an empty item.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError(f"{option} must be {form}, got {text!r}")
    items = [item.strip() for item in text.split(",")]
    if not all(items):
        raise ValueError(f"{option} has an empty item (two commas in a row, or one at an end) "
                         f"in {text!r}: it must be {form}")
    return items


def _no_repeats(option: str, values: list, text: str, what: str) -> None:
    repeated = sorted({v for v in values if values.count(v) > 1}, key=values.index)
    if repeated:
        shown = ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in repeated)
        raise ValueError(f"{option} must not repeat a {what}, got {shown} twice in {text!r}")


def parse_names(option: str, text: str, choices: Iterable[str] | None = None) -> tuple[str, ...]:
    """``"panda, ur5"`` -> ``("panda", "ur5")``.

    :param choices: the allowed names, or None for any.
    :raises ValueError: for an empty list or item, a repeated name, or a name not in ``choices``
        (listing them).
    """
    names = split_items(option, text, NAMES_FORM)
    _no_repeats(option, names, text, "name")
    if choices is not None:
        allowed = tuple(choices)
        for name in names:
            if name not in allowed:
                raise ValueError(f"{option} must be one of {allowed}, got {name!r} in {text!r}")
    return tuple(names)


def parse_numbers(option: str, text: str,
                  check: Callable[[str, float], float] | None = None) -> tuple[float, ...]:
    """``"6, 4,-2"`` -> ``(6.0, 4.0, -2.0)``: numbers, each passed to ``check(option, value)``
    (e.g. the tilt range check; without one, each must be finite), no count and no range.

    :raises ValueError: for an empty list or item, a non-number (NaN and infinities included),
        a repeated value, or what ``check`` raises.
    """
    values = []
    for item in split_items(option, text, NUMBERS_FORM):
        try:
            value = float(item)
        except ValueError:
            raise ValueError(f"{option} must be {NUMBERS_FORM}, got {text!r} ({item!r} is not "
                             "a number)") from None
        if check is not None:
            value = check(option, value)
        elif value - value != 0.0:  # NaN or an infinity
            raise ValueError(f"{option} must be finite numbers, got {item!r} in {text!r}")
        values.append(value)
    _no_repeats(option, values, text, "value")
    return tuple(values)


def _seed(option: str, part: str, item: str, text: str) -> int:
    if not part.isdigit():  # digits only: no sign, no decimal point
        raise ValueError(f"{option} must be {SEEDS_FORM}, got {text!r} ({item!r} is neither a "
                         "seed nor a range A-B)")
    return int(part)


def parse_seeds(option: str, text: str) -> tuple[int, ...]:
    """``"10"`` -> seeds 0..9; ``"0,3,7"`` -> (0, 3, 7); ``"0-2,7"`` -> (0, 1, 2, 7);
    ``"3-3"`` -> (3,).

    :raises ValueError: for an empty list or item, a count < 1, a negative or non-integer
        seed, an empty range (end before start), or a repeated seed.
    """
    items = split_items(option, text, SEEDS_FORM)
    if len(items) == 1 and "-" not in items[0]:
        count = _seed(option, items[0], items[0], text)
        if count < 1:
            raise ValueError(f"{option}: a count must be >= 1, got {text!r} (the seed 0 alone "
                             "is the range 0-0)")
        return tuple(range(count))
    seeds: list[int] = []
    for item in items:
        low, dash, high = (part.strip() for part in item.partition("-"))
        start = _seed(option, low, item, text)
        end = _seed(option, high, item, text) if dash else start
        if end < start:
            raise ValueError(f"{option}: the range {item!r} is empty: its end must be >= its "
                             f"start, got {text!r}")
        seeds.extend(range(start, end + 1))
    _no_repeats(option, seeds, text, "seed")
    return tuple(seeds)
