"""The one epoch rule of every service (services.runtime.epochs)."""

from __future__ import annotations

import pytest

from services.runtime.epochs import ACCEPT, NEW_EPOCH, STALE, EpochRule, EpochTracker


def actions(tracker: EpochTracker, seqs, session=None, drone="d1"):
    return [tracker.observe(drone, s, session).action for s in seqs]


def test_increasing_seqs_stay_in_one_epoch_and_gaps_are_reported():
    t = EpochTracker()
    assert actions(t, [0, 1, 2]) == [NEW_EPOCH, ACCEPT, ACCEPT]
    v = t.observe("d1", 7)
    assert (v.action, v.gap, v.epoch) == (ACCEPT, 4, 1)


def test_repeats_and_small_steps_back_are_stale():
    t = EpochTracker()
    actions(t, [10, 11, 12])
    assert actions(t, [12, 11, 5]) == [STALE, STALE, STALE]
    assert t.epoch("d1") == 1 and t.last_seq("d1") == 12


def test_a_bogus_seq_costs_two_epochs_not_the_drone():
    t = EpochTracker(EpochRule(max_gap=1000, restart_gap=64))
    actions(t, [1, 2, 3])
    v = t.observe("d1", 1_000_000)
    assert v.action == NEW_EPOCH and "jumped" in v.reason and v.epoch == 2
    v = t.observe("d1", 4)
    assert v.action == NEW_EPOCH and "restarted" in v.reason and v.epoch == 3
    assert actions(t, [5, 6]) == [ACCEPT, ACCEPT]


def test_a_restarted_drone_is_a_new_epoch_by_session_or_by_counting_from_the_start():
    t = EpochTracker()
    actions(t, [1, 2, 3], session=100)
    assert t.observe("d1", 4, session=101).action == NEW_EPOCH  # new session, whatever the seq
    assert t.observe("d1", 5, session=101).action == ACCEPT
    assert t.observe("d1", 1).action == NEW_EPOCH  # no session, but back to 1: a restart
    assert t.epoch("d1") == 3


def test_drones_are_independent():
    t = EpochTracker()
    actions(t, [50, 51], drone="a")
    assert t.observe("b", 3).action == NEW_EPOCH
    assert t.observe("a", 51).action == STALE and t.epoch("b") == 1


def test_rule_is_validated():
    with pytest.raises(ValueError, match="max_gap"):
        EpochRule(max_gap=0)
