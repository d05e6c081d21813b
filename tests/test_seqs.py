"""The one rule by which every service takes a source's next sequence number (``shared/seqs.py``): pure."""

from __future__ import annotations

import math

import pytest

from shared.seqs import RATE, SLACK, Seq, judge_seq, max_jump, too_far


def test_the_next_numbers_of_a_stream_are_taken_and_a_repeat_is_old():
    assert judge_seq(None, 0, 0.0) is Seq.FIRST
    assert judge_seq(-1, 7, 0.0) is Seq.FIRST  # "none yet", as the services that start at -1 keep it
    assert [judge_seq(4, s, 0.0) for s in (5, 6, 4 + SLACK)] == [Seq.NEXT] * 3  # drops within the slack
    assert judge_seq(4, 4, 0.0) is Seq.OLD and judge_seq(4, 0, 3600.0) is Seq.OLD  # each service's own rule


def test_a_jump_beyond_the_bound_is_too_far_and_the_bound_grows_with_the_time_passed():
    assert judge_seq(4, 4 + SLACK + 1, 0.0) is Seq.TOO_FAR
    assert judge_seq(4, 10**15, 0.0) is Seq.TOO_FAR and judge_seq(4, 10**15, 60.0) is Seq.TOO_FAR
    # a live camera that kept counting while its memory was down for an hour: 30 fps x 3600 s, taken
    assert judge_seq(100, 100 + 30 * 3600, 3600.0) is Seq.NEXT
    assert max_jump(0.0) == SLACK and max_jump(10.0) == SLACK + int(10 * RATE)
    assert judge_seq(4, 4 + max_jump(2.5), 2.5) is Seq.NEXT and judge_seq(4, 5 + max_jump(2.5), 2.5) is Seq.TOO_FAR


@pytest.mark.parametrize("elapsed", [-5.0, math.nan, -math.inf])
def test_a_clock_stepped_back_or_no_time_at_all_allows_only_the_slack(elapsed):
    assert max_jump(elapsed) == SLACK
    assert judge_seq(0, SLACK, elapsed) is Seq.NEXT and judge_seq(0, SLACK + 1, elapsed) is Seq.TOO_FAR


def test_a_time_beyond_any_clock_does_not_overflow():
    assert max_jump(1e300) == SLACK + 2**62 and judge_seq(0, 2**62, 1e300) is Seq.NEXT


def test_the_refusal_is_one_line_naming_the_number_and_the_last():
    line = too_far("frame of camera front", 10**15, 41, 0.25)
    assert "\n" not in line and "number 1000000000000000" in line and "(41, 0.2 s ago)" in line
    assert f"at most {SLACK + 250}" in line
