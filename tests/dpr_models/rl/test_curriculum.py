"""The reverse curriculum's schedule on made-up episode outcomes: where each demo's start begins, when it moves
back and by how much, what counts towards a move, and its state through a resume. No simulator."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dpr_models.rl.curriculum import ReverseCurriculum


def _iteration(c: ReverseCurriculum, demo: int, outcomes: str) -> bool:
    """Episodes from `demo`'s current start ending as `outcomes` says (1: success), then the iteration's advance()."""
    for ok in outcomes:
        c.record(demo, int(c.pointers[demo]), ok == "1")
    return c.advance()


def test_reverse_curriculum_moves_a_mastered_start_back_and_resumes():
    from dpr_models.rl.curriculum import ReverseCurriculum

    c = ReverseCurriculum(np.array([10, 4]), step=3, threshold=0.75, window=4)
    assert c.pointers.tolist() == [9, 3] and c.remaining() == 1.0
    for ok in (True, True, False, True):
        c.record(0, 9, ok)
    c.record(0, 5, True)  # not from the current start: ignored
    for ok in (True, False, False, True):
        c.record(1, 3, ok)
    assert c.advance() and c.pointers.tolist() == [6, 3]  # 3 of 4 moves demo 0; 2 of 4 keeps demo 1
    again = ReverseCurriculum(np.array([10, 4]), step=3, threshold=0.75, window=4)
    again.load_state_dict(json.loads(json.dumps(c.state_dict())))
    assert again.pointers.tolist() == [6, 3] and [list(r) for r in again.recent] == [[], [True, False, False, True]]
    for _ in range(4):
        again.record(1, 3, True)
    assert again.advance() and again.pointers.tolist() == [6, 0]  # never before the first step
    for _ in range(4):
        again.record(1, 0, True)
    assert not again.advance() and again.pointers[1] == 0


def test_a_start_moves_back_on_a_full_window_at_the_threshold_until_the_first_step():
    c = ReverseCurriculum(np.array([10]), step=3, threshold=0.75, window=4)
    assert not _iteration(c, 0, "111") and c.pointers[0] == 9  # a window not yet full decides nothing
    assert _iteration(c, 0, "0") and c.pointers[0] == 6  # 3 of the last 4: 0.75, the threshold itself, moves it
    # the window starts empty at the new start: what was learnt at the old one counts for nothing there
    assert [list(r) for r in c.recent] == [[]] and not _iteration(c, 0, "111") and c.pointers[0] == 6
    assert c.remaining() == pytest.approx(6 / 9)
    assert _iteration(c, 0, "1") and c.pointers[0] == 3
    assert _iteration(c, 0, "1111") and c.pointers[0] == 0 and c.remaining() == 0.0
    assert not _iteration(c, 0, "1111") and c.pointers[0] == 0  # the demo's first step: the task's own start


def test_only_the_last_window_of_episodes_counts_and_a_half_successful_start_stays():
    c = ReverseCurriculum(np.array([20, 20]), step=5, threshold=0.75, window=4)
    for _ in range(5):  # 50%, iteration after iteration: below the threshold, never moves
        assert not _iteration(c, 0, "10")
    assert c.pointers.tolist() == [19, 19]
    # failures that have left the window no longer hold it back: of 0,0,1,1,1,1 the last 4 all succeed
    assert _iteration(c, 1, "001111") and c.pointers.tolist() == [19, 14]
    assert c.remaining() == pytest.approx((19 / 19 + 14 / 19) / 2)


def test_episodes_from_elsewhere_do_not_count():
    c = ReverseCurriculum(np.array([6, 6]), step=2, threshold=0.5, window=2)
    for demo, step in ((0, 4), (0, 0), (2, 5), (-1, 5)):  # an old start, another step, no such demo (-1: the task's)
        c.record(demo, step, True)
    assert not c.advance() and c.pointers.tolist() == [5, 5] and [list(r) for r in c.recent] == [[], []]
    assert not _iteration(c, 1, "0") and _iteration(c, 1, "1") and c.pointers.tolist() == [5, 3]  # 1 of 2 >= 0.5


def test_a_saved_curriculum_that_does_not_fit_the_runs_demos_is_refused():
    c = ReverseCurriculum(np.array([10, 4]), step=3, threshold=0.75, window=4)
    with pytest.raises(ValueError, match=r"\(3 demos\) do not fit the run's 2 replayed demos"):
        c.load_state_dict({"pointers": [1, 2, 3], "recent": [[], [], []]})
    with pytest.raises(ValueError, match="do not fit"):
        c.load_state_dict({"pointers": [9, 4], "recent": [[], []]})  # past demo 1's last step (3)
    c.load_state_dict(json.loads(json.dumps({"pointers": [0, 3], "recent": [[True], []]})))
    assert c.pointers.tolist() == [0, 3] and c.recent[0].maxlen == 4
