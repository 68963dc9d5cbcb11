"""When a light that changed counts as stopped (andon.engine.gl.settle): two frames
unchanged, or, for a light moved step by step, twice the frames of its last step."""

from __future__ import annotations

from andon.engine.gl.settle import SETTLE_MAX, STILL_FRAMES, Stillness, advance, settle_frames


def _settled_frames(values: list[int]) -> list[bool]:
    out, record = [], None
    for v in values:
        record = advance(record, v)
        out.append(record.settled)
    return out


def test_settle_frames_follow_the_step_before() -> None:
    assert STILL_FRAMES == 2
    assert settle_frames(None) == 2 and settle_frames(1) == 2  # first value; moved every frame
    assert settle_frames(3) == 6 and settle_frames(5) == 10  # steps of three and five frames
    assert SETTLE_MAX == 16
    assert settle_frames(SETTLE_MAX) == SETTLE_MAX  # the wait never grows past the cap
    assert settle_frames(SETTLE_MAX + 1) == 2  # a change long after the one before: an edit


def test_a_value_changed_every_third_frame_never_settles_until_it_stops() -> None:
    steps = [k // 3 for k in range(30)]  # a drag sending a new value every third frame
    assert not any(_settled_frames(steps)[3:])
    stopped = _settled_frames(steps + [steps[-1]] * 8)
    # the last value came at frame 27 after a step of three: it counts from its sixth frame
    assert stopped[30:] == [False, False, True, True, True, True, True, True]


def test_a_value_moved_every_frame_or_edited_once_settles_after_two_frames() -> None:
    every = _settled_frames(list(range(10)) + [9] * 3)
    assert every[:10] == [False] * 10 and every[10:] == [True] * 3
    once = _settled_frames([0] * 20 + [1] * 3)  # one edit after a long stand
    assert once[19] and once[20:] == [False, True, True]
    first = advance(None, "a")
    assert first == Stillness("a", 1, None) and not first.settled
    assert first.next("a").settled
