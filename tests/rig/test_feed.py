"""The change feed: tokens carry the process's epoch, and readers are woken by a change, not a timer."""

from __future__ import annotations

import asyncio
import threading

from lightdome.rig.feed import SECTIONS, ChangeFeed


def test_a_token_of_another_epoch_or_from_the_future_means_everything():
    feed, before_restart = ChangeFeed(), ChangeFeed()
    assert feed.epoch != before_restart.epoch
    token = feed.publish("servos", "servos", {})
    assert token == f"{feed.epoch}-2" and feed.token == token
    assert feed.counter_of(token) == 2
    before_restart.publish("servos", "servos", {})
    for foreign in (before_restart.token, "0", "57", f"{feed.epoch}-99", f"{feed.epoch}-x", "", None):
        assert feed.counter_of(foreign) == 0, foreign
    assert feed.changed_since(0) == list(SECTIONS)
    assert [e[1] for e in feed.events_since(feed.counter_of("0"))] == ["servos"]


def test_sections_report_only_what_changed_after_a_token():
    feed = ChangeFeed()
    seen = feed.counter
    feed.publish("estop", "estop", {"estop": True})
    assert feed.changed_since(seen) == ["estop"]
    seen = feed.counter
    feed.publish("session", "state", {"state": "running"})
    assert feed.changed_since(seen) == ["session", "sessions"]  # the list shows the session too
    assert feed.changed_since(feed.counter) == []


def test_an_async_waiter_is_woken_by_a_publish_from_another_thread():
    feed = ChangeFeed()

    async def scenario():
        seen = feed.counter
        task = asyncio.create_task(feed.wait_async(seen, timeout=60))
        while not feed._async_waiters:  # the waiter is registered (a condition, not a delay)
            await asyncio.sleep(0)
        publisher = threading.Thread(target=feed.publish, args=("session", "progress", {"frame": 1}))
        publisher.start()
        woke = await asyncio.wait_for(task, 30)
        publisher.join(5)
        quiet = await feed.wait_async(feed.counter, timeout=0)
        return woke, quiet

    woke, quiet = asyncio.run(scenario())
    assert woke is True and quiet is False
    assert not feed._async_waiters  # nobody left registered
    assert feed.counter == 2
