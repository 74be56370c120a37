"""backends.map_on_pool: the process pool of studies and training, with retries of dead workers."""

import os
from pathlib import Path

import pytest

from fbmpc_gym.evaluation import backends


def _dies_once(marker: str, value: int) -> int:
    """Kills its own worker process the first time, returns ``value`` the second."""
    path = Path(marker)
    if not path.exists():
        path.write_text("died")
        os._exit(1)
    return value


def _always_dies() -> None:
    os._exit(1)


def _raises(text: str) -> None:
    raise ValueError(text)


def test_a_dead_worker_is_retried_and_a_second_death_is_reported(tmp_path):
    done, lost = {}, {}
    items = [("once", 7), ("always", None), ("raises", None)]

    def args(item):
        name, value = item
        if name == "once":
            return (str(tmp_path / "marker"), value)
        return ("bad value",) if name == "raises" else ()

    calls = {"once": _dies_once, "always": _always_dies, "raises": _raises}
    for item in items:  # one pool per item, so that each death breaks only its own pool
        backends.map_on_pool(calls[item[0]], [item], args,
                             lambda it, result: done.__setitem__(it[0], result),
                             lambda it, reason: lost.__setitem__(it[0], reason),
                             workers=1, max_retries=1)
    assert done == {"once": 7}
    assert lost["always"] == "worker process died 2 time(s)"
    assert lost["raises"] == "worker error: ValueError: bad value"


def test_no_retry_reports_the_first_death(tmp_path):
    lost = {}
    backends.map_on_pool(_dies_once, ["x"], lambda item: (str(tmp_path / "marker"), 1),
                         lambda item, result: pytest.fail("the worker died"),
                         lambda item, reason: lost.__setitem__(item, reason),
                         workers=2, max_retries=0)
    assert lost == {"x": "worker process died 1 time(s)"}
