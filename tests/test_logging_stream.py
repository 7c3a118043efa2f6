"""``omr``'s logging writes to the stderr of the moment a record is emitted (tools/cli.py setup_logging).

The socketcand hub tests printed "--- Logging error --- ValueError: I/O operation on closed file" at exit: an
earlier test's ``main()`` had bound the root handler to pytest's capture stream of that test, closed since, and
the hub's session threads (daemon threads ending with the interpreter) logged their disconnects into it.
"""

from __future__ import annotations

import io
import logging
import sys
import threading

import pytest

from tools.cli import setup_logging


@pytest.fixture
def restore_logging():
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


def test_a_record_after_the_setup_stream_closed_goes_to_the_current_stderr(monkeypatch, restore_logging) -> None:
    first = io.StringIO()
    monkeypatch.setattr(sys, "stderr", first)  # e.g. pytest's capture of the test that ran main()
    setup_logging(2)
    logging.getLogger("hil.socketcand_hub").debug("while set up")
    first.close()  # that test ended: its stream is closed
    now = io.StringIO()
    monkeypatch.setattr(sys, "stderr", now)
    th = threading.Thread(target=logging.getLogger("hil.socketcand_hub").debug, args=("client %s disconnected",
                                                                                        "127.0.0.1:1"))
    th.start()  # from another thread, as the hub's session threads log
    th.join()
    text = now.getvalue()
    assert "Logging error" not in text and "closed file" not in text, text
    assert "omr: DEBUG: hil.socketcand_hub: client 127.0.0.1:1 disconnected" in text


def test_main_called_from_python_leaves_the_callers_logging_as_it_was(restore_logging, capsys) -> None:
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    quiet = logging.getLogger("can.interfaces.socketcand.socketcand")
    quiet.setLevel(logging.NOTSET)
    from tools.cli import main

    assert main(["-vv", "describe-config"]) == 0  # omr -vv: debug logging while the command runs
    assert root.handlers == handlers and root.level == level  # then the caller's again (pytest's, here)
    assert main(["describe-config"]) == 0  # without -vv, python-can's socketcand client is set to ERROR
    assert root.handlers == handlers and root.level == level and quiet.level == logging.NOTSET
