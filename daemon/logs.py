"""Logging for the daemon: records go through a queue to their own thread, so nothing time-critical ever blocks
on a log write. Under systemd (JOURNAL_STREAM set) each line carries its syslog priority for journald."""

from __future__ import annotations

import logging
import logging.handlers
import os
import queue
import sys

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}


class JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"<{_PRIORITY.get(record.levelno, 6)}>{super().format(record)}"


def setup_logging(level: str) -> logging.handlers.QueueListener:
    """Install the queue handler on the root logger; the caller stops the returned listener at exit."""
    stream = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        stream.setFormatter(JournalFormatter("%(name)s: %(message)s"))
    else:
        stream.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    records: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(records)]
    root.setLevel(logging.WARNING)
    logging.getLogger("tether").setLevel(level)
    listener = logging.handlers.QueueListener(records, stream, respect_handler_level=True)
    listener.start()
    return listener
