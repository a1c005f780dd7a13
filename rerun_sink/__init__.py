"""Where a Rerun recording goes: the ``--rerun`` sink spec and opening a recording stream on it.

Below everything that records (the control process's energy traces in ``deploy.recording``,
a training run's curves in ``training.recording``), so that neither depends on the other for
it. Standard library only at import; Rerun is imported when a stream is opened.
"""

from rerun_sink.sink import (
    DEFAULT_VIEWER_PORT,
    LOOPBACK,
    SINK_HELP,
    RerunSink,
    open_stream,
    parse_sink,
)

__all__ = ["DEFAULT_VIEWER_PORT", "LOOPBACK", "SINK_HELP", "RerunSink", "open_stream", "parse_sink"]
