"""tofjax.studies.claims: a live lock keeps other workers off a cell, a stale one is taken over."""

import os
import time

import pytest

from tofjax.studies import claims


def test_a_live_claim_excludes_others_until_released(tmp_path):
    first = claims.claim(str(tmp_path), stale_after_s=60, heartbeat_s=0.05)
    assert first is not None
    assert claims.claim(str(tmp_path), stale_after_s=60, heartbeat_s=0.05) is None
    assert claims.holder(str(tmp_path), stale_after_s=60) == first.owner
    first.release()
    assert not (tmp_path / claims.LOCK_FILE).exists() and claims.holder(str(tmp_path)) is None
    with claims.claim(str(tmp_path), stale_after_s=60, heartbeat_s=0.05) as again:
        assert again is not None and not again.lost


def test_the_heartbeat_keeps_a_claim_alive_and_a_stale_one_is_taken_over(tmp_path):
    lock = tmp_path / claims.LOCK_FILE
    held = claims.claim(str(tmp_path), stale_after_s=0.5, heartbeat_s=0.05)
    time.sleep(1.0)  # twice the staleness: only the heartbeat keeps it live
    assert claims.claim(str(tmp_path), stale_after_s=0.5, heartbeat_s=0.05) is None
    held._stop.set()  # the worker stops beating (killed, stalled) without releasing
    held._thread.join()
    old = time.time() - 10
    os.utime(lock, (old, old))
    taker = claims.claim(str(tmp_path), stale_after_s=0.5, heartbeat_s=0.05)
    assert taker is not None and claims.read_owner(str(lock)) == taker.owner != held.owner
    held.release()  # the old holder's release leaves the new claim alone
    assert claims.read_owner(str(lock)) == taker.owner
    taker.release()


def test_a_claim_taken_over_is_marked_lost(tmp_path):
    held = claims.claim(str(tmp_path), stale_after_s=30, heartbeat_s=0.05)
    (tmp_path / claims.LOCK_FILE).write_text('{"owner": "someone else"}')
    deadline = time.time() + 5
    while not held.lost and time.time() < deadline:
        time.sleep(0.02)
    assert held.lost
    held.release()
    assert claims.read_owner(str(tmp_path / claims.LOCK_FILE)) == "someone else"


def test_heartbeat_must_be_shorter_than_staleness(tmp_path):
    with pytest.raises(ValueError, match="heartbeat_s"):
        claims.claim(str(tmp_path), stale_after_s=1, heartbeat_s=5)
