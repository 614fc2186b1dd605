"""Whose reply is an error line (connectors/tcp requests.py): named, else in order, else the command's."""

from __future__ import annotations

import time

from fleetmesh.connectors.tcp.requests import Requests


def test_an_error_naming_a_keepalive_line_is_the_keepalives() -> None:
    req = Requests(["ping", "status"], lifetime=5.0)
    req.asked("ping")
    assert not req.commands_error("CommandError: ping", "goto goal_1", time.monotonic(), command_answered=False)
    assert req.commands_error("CommandError: goto goal_1", "goto goal_1", time.monotonic(), False)


def test_the_longest_named_line_wins() -> None:
    req = Requests(["echo"], lifetime=5.0)
    req.asked("echo")
    assert req.commands_error("CommandError: echo hi", "echo hi", time.monotonic(), False)


def test_an_error_naming_nothing_goes_to_the_earliest_request_waiting() -> None:
    req = Requests(["noop"], lifetime=5.0)
    req.asked("noop")  # asked before the command
    command_at = time.monotonic()
    assert not req.commands_error("ERR", "go 1", command_at, False)  # the keepalive's, now answered
    assert req.commands_error("ERR", "go 1", command_at, False)  # then the command's


def test_a_command_already_answered_leaves_a_later_error_to_the_keepalive() -> None:
    req = Requests(["noop"], lifetime=5.0)
    command_at = time.monotonic()
    req.asked("noop")
    assert not req.commands_error("ERR", "go 1", command_at, command_answered=True)
    assert req.commands_error("ERR", "go 1", command_at, command_answered=True)  # nothing else open


def test_a_normal_line_answers_the_keepalive_and_old_requests_expire() -> None:
    req = Requests(["noop", "status"], lifetime=5.0)
    req.asked("noop")
    req.received()  # its answer
    assert req.commands_error("ERR", "go 1", time.monotonic(), True)
    poll = req.asked("status", poll=True)
    req.received()  # a poll is answered by its reply's end, not by a line
    assert not req.commands_error("ERR", "go 1", time.monotonic(), True)
    req.answered(poll)
    quick = Requests(["noop"], lifetime=0.0)
    quick.asked("noop")
    time.sleep(0.01)
    assert quick.commands_error("ERR", "go 1", time.monotonic(), True)
