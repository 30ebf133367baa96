"""One exception family for everything ingest refuses: callers catch :class:`IngestError`."""

from __future__ import annotations


class IngestError(Exception):
    """A recording (or part of one) that cannot be read.

    ``str(error)`` is the one-line form of the CLI contract: ``<file>: <channel>: <what>``, the channel
    ``file`` where the file as a whole is at fault (``channel`` is then ``-``).
    """

    def __init__(self, file: str, channel: str, what: str):
        super().__init__(f"{file}: {'file' if channel == '-' else channel}: {what}")
        self.file, self.channel, self.what = str(file), channel, what


class NotAnMcapFile(IngestError):
    """The file does not start with the MCAP magic (or is empty)."""


class SchemaMismatch(IngestError):
    """A channel's schema or encoding is not the contract's."""


class MissingChannel(IngestError):
    """A required channel (``/indicating/pressure``) is absent."""


class DbcError(IngestError):
    """The DBC (attached, shipped or given) does not parse."""
