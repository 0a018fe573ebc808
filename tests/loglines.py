"""A handler that keeps the messages of the granmpi logger (which does not propagate)."""

import logging


class LogLines(logging.Handler):
    """``with LogLines(logger) as lines:`` ... ``lines.lines``: the INFO and higher messages."""

    def __init__(self, logger):
        super().__init__(logging.INFO)
        self.logger, self.lines = logger, []

    def emit(self, record):
        self.lines.append(record.getMessage())

    def __enter__(self):
        self.logger.addHandler(self)
        return self

    def __exit__(self, *exc):
        self.logger.removeHandler(self)
