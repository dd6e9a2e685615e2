"""The reactor that serves the emulated robot: timed calls in order, readers before timers,
cancelling, and a failing callback kept rather than lost."""

import os
import threading
import time

import pytest

from fakes.reactor import COALESCE_S, Reactor

pytestmark = pytest.mark.timeout(20)


@pytest.fixture
def reactor():
    r = Reactor()
    yield r
    r.stop()


def wait_for(event: threading.Event) -> None:
    assert event.wait(5.0)


def test_timed_calls_run_in_due_order_and_equal_times_in_the_order_asked(reactor):
    calls, done = [], threading.Event()
    at_s = time.monotonic() + 0.02
    reactor.call_at(at_s + 0.01, lambda: (calls.append("late"), done.set()))
    reactor.call_at(at_s, lambda: calls.append("first"))
    reactor.call_at(at_s, lambda: calls.append("second"))
    reactor.start()
    wait_for(done)
    assert calls == ["first", "second", "late"]


def test_calls_due_close_together_share_one_wake_up_none_sooner_than_due(reactor):
    calls, done = [], threading.Event()
    due_s = time.monotonic() + 0.02
    reactor.call_at(due_s, lambda: calls.append(("first", time.monotonic())))
    reactor.call_at(due_s + COALESCE_S / 2, lambda: calls.append(("second", time.monotonic())))
    reactor.call_at(due_s + 0.01, done.set)
    reactor.start()
    wait_for(done)
    assert [name for name, _ in calls] == ["first", "second"]
    # the loop slept until the second was due and ran both then
    assert calls[0][1] >= due_s + COALESCE_S / 2


def test_a_readable_fd_is_served_before_the_timed_calls_then_due(reactor):
    r, w = os.pipe()
    calls, done = [], threading.Event()
    try:
        reactor.add_reader(r, lambda: calls.append(os.read(r, 16)))
        os.write(w, b"x")
        reactor.call_at(time.monotonic(), lambda: (calls.append("timer"), done.set()))
        reactor.start()
        wait_for(done)
        assert calls == [b"x", "timer"]
    finally:
        reactor.stop()
        os.close(r)
        os.close(w)


def test_a_cancelled_call_never_runs(reactor):
    calls, done = [], threading.Event()
    # far enough ahead that a machine stalled between start and cancel is not a race
    at_s = time.monotonic() + 0.5
    timer = reactor.call_at(at_s, lambda: calls.append("cancelled"))
    reactor.call_at(at_s + 0.01, done.set)
    reactor.start()
    reactor.cancel(timer)
    wait_for(done)
    assert calls == []


def test_cancel_from_another_thread_waits_for_the_callback_running(reactor):
    entered, finished = threading.Event(), []

    def slow() -> None:
        entered.set()
        time.sleep(0.05)
        finished.append(True)

    timer = reactor.call_at(time.monotonic(), slow)
    reactor.start()
    wait_for(entered)
    reactor.cancel(timer)
    assert finished == [True]


def test_a_failing_callback_ends_the_loop_and_is_kept(reactor):
    after = []
    reactor.call_at(time.monotonic(), lambda: 1 / 0)
    reactor.call_at(time.monotonic() + 0.01, lambda: after.append(True))
    reactor.start()
    deadline_s = time.monotonic() + 5.0
    while reactor.error is None and time.monotonic() < deadline_s:
        time.sleep(0.001)
    assert isinstance(reactor.error, ZeroDivisionError)
    time.sleep(0.03)
    assert after == []


def test_stop_is_idempotent_and_a_stopped_reactor_takes_no_start():
    reactor = Reactor()
    reactor.start()
    reactor.stop()
    reactor.stop()
    reactor.start()
    ran = []
    reactor.call_at(time.monotonic(), lambda: ran.append(True))
    time.sleep(0.02)
    assert ran == []


def test_quiet_only_with_nothing_timed_nothing_unread_and_no_callback_running(reactor):
    r, w = os.pipe()
    entered, release = threading.Event(), threading.Event()
    try:
        reactor.add_reader(r, lambda: os.read(r, 16))
        assert reactor.quiet()
        timer = reactor.call_at(time.monotonic() + 60, lambda: None)
        assert not reactor.quiet()  # a timed call to come (a chunk still to release)
        reactor.cancel(timer)
        assert reactor.quiet()
        os.write(w, b"x")
        assert not reactor.quiet()  # bytes not yet read (the reactor is not started)

        def busy() -> None:  # a callback under way holds the answer it will send
            entered.set()
            release.wait(5.0)

        reactor.call_at(time.monotonic(), busy)
        reactor.start()
        wait_for(entered)
        answer = []
        asking = threading.Thread(target=lambda: answer.append(reactor.quiet()))
        asking.start()
        asking.join(0.2)
        assert asking.is_alive() and not answer  # it waits for the callback to end
        release.set()
        asking.join(5.0)
        assert answer == [True]  # the bytes read, the timer run: nothing in flight
    finally:
        release.set()
        os.close(r)
        os.close(w)


def test_the_quiet_hooks_run_when_quiet_is_found_and_only_then(reactor):
    r, w = os.pipe()
    calls: list[str] = []

    def hook() -> None:
        calls.append("hook")

    try:
        reactor.add_reader(r, lambda: os.read(r, 16))
        reactor.add_quiet_hook(hook)
        os.write(w, b"x")
        assert not reactor.quiet() and calls == []  # bytes unread: not quiet, no hook
        os.read(r, 16)
        assert reactor.quiet() and calls == ["hook"]
        reactor.remove_quiet_hook(hook)
        reactor.remove_quiet_hook(hook)  # idempotent
        assert reactor.quiet() and calls == ["hook"]
    finally:
        os.close(r)
        os.close(w)
