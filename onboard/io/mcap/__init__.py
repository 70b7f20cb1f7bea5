"""MCAP files: the onboard tick log, its crash-safe chunk flush, one schema table.

:mod:`onboard.io.mcap.schemas` (every channel's JSON schema, the recorder's too),
:mod:`onboard.io.mcap.ticklog` (:class:`TickLog`, :func:`read_records`).
"""

from onboard.io.mcap.ticklog import LogRecord, TickLog, flush_writer, log_files, read_records

__all__ = ["LogRecord", "TickLog", "flush_writer", "log_files", "read_records"]
