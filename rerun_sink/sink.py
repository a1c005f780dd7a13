"""The ``--rerun`` sink of a recording and the stream opened on it.

Sinks: ``save:PATH`` (an .rrd file), ``spawn[:PORT]`` (start a viewer, needs the ``rerun``
viewer binary and a display; default port 9876), ``serve[:PORT]`` (a gRPC server a viewer
connects to with ``rerun rerun+http://127.0.0.1:PORT/proxy``). ``serve`` binds 127.0.0.1 only
(``rr.serve_grpc`` would bind 0.0.0.0): a host other than 127.0.0.1 or localhost in
``serve:HOST:PORT`` is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_VIEWER_PORT = 9876
LOOPBACK = "127.0.0.1"
#: What a sink spec may be, for the error messages.
SINK_HELP = "expected save:PATH, spawn[:PORT] or serve[:PORT] (e.g. save:run.rrd)"


@dataclass(frozen=True)
class RerunSink:
    """Where a recording goes: ``save`` (``path``), ``spawn`` or ``serve`` (``port``)."""

    kind: str
    path: Path | None = None
    port: int | None = None

    def __str__(self) -> str:
        if self.kind == "save":
            return f"save:{self.path}"
        return f"{self.kind}:{self.port}"


def _port(text: str, spec: str) -> int:
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise ValueError(f"--rerun {spec!r}: port {text!r} must be 1-65535; {SINK_HELP}")
    return int(text)


def parse_sink(spec: str | None) -> RerunSink | None:
    """``save:PATH`` | ``spawn[:PORT]`` | ``serve[:[HOST:]PORT]`` -> :class:`RerunSink`.

    ``serve`` listens on 127.0.0.1 only; another HOST raises ValueError."""
    if spec is None:
        return None
    kind, sep, rest = spec.partition(":")
    if kind == "save":
        if not rest:
            raise ValueError(f"--rerun {spec!r}: {SINK_HELP}")
        return RerunSink("save", path=Path(rest))
    if kind == "spawn":
        if sep and not rest:
            raise ValueError(f"--rerun {spec!r}: {SINK_HELP}")
        return RerunSink("spawn", port=_port(rest, spec) if rest else DEFAULT_VIEWER_PORT)
    if kind == "serve":
        if sep and not rest:
            raise ValueError(f"--rerun {spec!r}: {SINK_HELP}")
        host, _, port = rest.rpartition(":")
        if host and host not in (LOOPBACK, "localhost"):
            raise ValueError(
                f"--rerun {spec!r}: serve binds {LOOPBACK} only (the recording "
                f"would be readable from the network); use serve:PORT"
            )
        return RerunSink("serve", port=_port(port, spec) if port else DEFAULT_VIEWER_PORT)
    raise ValueError(f"--rerun {spec!r}: {SINK_HELP}")


def open_stream(
    sink: RerunSink, application_id: str, blueprint: Any = None
) -> tuple[Any, str | None]:
    """A new ``rr.RecordingStream`` connected to `sink` (with `blueprint` as its default
    layout); returns (stream, URI of a ``serve`` sink or None). ``serve`` binds 127.0.0.1."""
    import rerun as rr

    rec = rr.RecordingStream(application_id)
    uri = None
    if sink.kind == "save":
        if sink.path is None:
            raise ValueError(f"Rerun sink {sink.kind!r} without a path; {SINK_HELP}")
        sink.path.parent.mkdir(parents=True, exist_ok=True)
        rec.save(str(sink.path), default_blueprint=blueprint)
    elif sink.kind == "spawn":
        rec.spawn(port=sink.port, default_blueprint=blueprint)
    elif sink.kind == "serve":
        # RelayServerSink is the name from rerun-sdk 0.47 on; older releases call it
        # GrpcServerSink (deprecated alias since).
        server_sink = getattr(rr, "RelayServerSink", None) or rr.GrpcServerSink
        server = server_sink(bind_ip=LOOPBACK, port=sink.port)
        rec.set_sinks(server, default_blueprint=blueprint)
        uri = server.uri
    else:
        raise ValueError(f"unknown Rerun sink {sink.kind!r}")
    return rec, uri
