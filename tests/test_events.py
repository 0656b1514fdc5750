"""The event container and the shared checks / re-chunking of EventSource."""

import numpy as np
import pytest

from pcaflow.datasets.events import ArraySource, EventArray
from pcaflow.errors import EventFileError


def _ev(t, x=None, y=None, p=None, w=10, h=10):
    n = len(t)
    return EventArray.from_arrays(t, x if x is not None else [0] * n, y if y is not None else [0] * n,
                                  p if p is not None else [1] * n, w, h)


def test_container_checks_dtypes_and_lengths():
    with pytest.raises(TypeError):
        EventArray(np.zeros(2), np.zeros(2, np.uint16), np.zeros(2, np.uint16), np.zeros(2, np.int8), 4, 4)
    with pytest.raises(ValueError):
        EventArray(np.zeros(2, np.int64), np.zeros(1, np.uint16), np.zeros(2, np.uint16),
                   np.zeros(2, np.int8), 4, 4)
    ev = _ev([1, 2], p=[0, 1])
    assert ev.p.tolist() == [-1, 1]
    assert len(ev[1]) == 1 and ev[1].t[0] == 2 and len(ev[-1]) == 1 and ev[-1].t[0] == 2


@pytest.mark.parametrize("inner, outer", [(1, 3), (7, 5), (100, 100), (3, 1000)])
def test_chunking_is_independent_of_reader_blocks(inner, outer):
    rng = np.random.default_rng(0)
    ev = _ev(np.sort(rng.integers(0, 10**6, 257)), rng.integers(0, 10, 257), rng.integers(0, 10, 257))
    chunks = list(ArraySource(ev, chunk_events=inner).chunks(outer))
    assert all(len(c) == outer for c in chunks[:-1])
    assert EventArray.concatenate(chunks).equals(ev)


def test_time_windows_keep_empty_windows_and_order():
    ev = _ev([0, 5, 10, 35, 36, 90])
    wins = list(ArraySource(ev, chunk_events=2).time_windows(20))
    assert [w.t.tolist() for w in wins] == [[0, 5, 10], [35, 36], [], [], [90]]
    wins = list(ArraySource(ev).time_windows(20, start_us=30))
    assert [w.t.tolist() for w in wins] == [[35, 36], [], [], [90]]  # [30,50) .. [90,110)


def test_order_checked_across_chunks_and_sort_repair_counts():
    ev = _ev([0, 5, 3, 9])
    with pytest.raises(EventFileError, match="event #2"):
        ArraySource(ev, chunk_events=2).read()
    src = ArraySource(ev, chunk_events=2, sort=True)
    assert src.read().t.tolist() == [0, 3, 5, 9] and src.repairs["sorted_out_of_order"] == 2


def test_order_checks_do_not_overflow_at_extreme_times():
    """``np.diff`` of -2**62 and 2**62 is 2**63, which wraps to a negative int64: the order
    check compares neighbours instead, so these increasing times pass and a real decrease
    between extremes is still found."""
    big = 2 ** 62
    ev = _ev([-big, big, np.iinfo(np.int64).max])
    assert ArraySource(ev, chunk_events=2).read().t.tolist() == ev.t.tolist()
    src = ArraySource(ev, sort=True)
    assert src.read().t.tolist() == ev.t.tolist() and src.repairs["sorted_out_of_order"] == 0
    with pytest.raises(EventFileError, match="event #1"):
        ArraySource(_ev([big, -big, big])).read()


def test_off_sensor_error_and_drop():
    ev = _ev([0, 1, 2], x=[0, 10, 3], w=10)
    with pytest.raises(EventFileError, match="x=10.*outside the 10x10 sensor"):
        ArraySource(ev).read()
    src = ArraySource(ev, drop_off_sensor=True)
    assert src.read().t.tolist() == [0, 2] and src.repairs["dropped_off_sensor"] == 1


def test_empty_source():
    src = ArraySource(EventArray.empty(4, 4))
    assert len(src.read()) == 0 and list(src.time_windows(10)) == []
