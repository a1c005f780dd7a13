"""Latency benchmark of the deployment pair (``passive-rl bench deploy``).

:func:`bench_deploy` runs the real ``serve`` and ``control`` processes (subprocesses, over Zenoh
on 127.0.0.1) with an untrained checkpoint and a deployment key made on the fly (every message
signed and verified, as deployed), for ``duration`` seconds of control loop, and reports, from
the controller's raw timing arrays (``control --timing``):

* tick period p50/p99/max and its error ``|period - 1 ms|`` (p50/p99/max), the share of
  missed 1 ms deadlines;
* observation-to-action latency (observation published -> its action applied, controller
  clock, so quantised to the 1 ms tick) p50/p99/max and the age of the action in force
  (every tick that does not hold) p50/p99/max;
* the server's time per answer, two ways: ``inference_ms``, the actions' ``t_send_ns -
  t_recv_ns`` (the observation's MAC check and decoding, then the policy), and
  ``policy_inference_ms``, the policy alone (the server's own record, from its ``stopped``
  line);

next to a bare Zenoh round trip measured in the same run, before the control loop starts,
with the same session configuration (:func:`deploy.transport.session_config`) and the same
publisher settings as the deployment's (express, real-time priority): pub/sub ping-pong with
the protocol's payload sizes (68 bytes out, 80 back) and request/reply (``session.get``
against a queryable), both against an echo subprocess.

Goals printed next to the figures: missed deadlines < 1 %, p99 period error < 0.5 ms,
observation-to-action p99 within 2 policy periods, policy inference p99 <= 0.5 ms, and
observation-to-action p99 <= 2 x (bare pub/sub round trip p99 + ``t_send - t_recv`` p99): what
the network and the server take at worst, with as much again for the tick the action waits for
and the wake-ups of the two processes.

Stand-alone: ``python -m bench.deploy --duration 10``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.auth import write_key
from deploy.subprocesses import PythonProcess, free_port

ECHO_PREFIX = "passive_rl/bench"

GOALS = {
    "missed_share_lt_1pct": "missed deadlines < 1 %",
    "period_error_p99_lt_0p5ms": "p99 period error < 0.5 ms",
    "obs_to_action_p99_within_2_periods": "observation-to-action p99 <= 2 policy periods",
    "policy_inference_p99_le_0p5ms": "policy inference p99 <= 0.5 ms",
    "obs_to_action_p99_le_2x_rtt_plus_server": "observation-to-action p99 <= 2 x (bare "
    "round trip p99 + server p99)",
}
#: Policy inference p99 goal (ms), CPU.
POLICY_INFERENCE_P99_MS = 0.5


def _percentiles(x) -> dict[str, Any]:
    from deploy.ticklog import percentiles

    return percentiles(np.asarray(x, dtype=np.float64))


def echo(endpoint: str, prefix: str = ECHO_PREFIX, duration: float | None = None) -> None:
    """The echo peer of the Zenoh round trip: listens on ``endpoint``; answers each
    ``PREFIX/ping`` with an 80-byte ``PREFIX/pong`` and each query on ``PREFIX/query``."""
    import zenoh

    from deploy.protocol import ACTION_SIZE
    from deploy.transport import publisher_qos, session_config, stop_on_signals

    stop = threading.Event()
    reply = bytes(ACTION_SIZE)
    with stop_on_signals(stop), zenoh.open(session_config(listen=[endpoint])) as session:
        pub = session.declare_publisher(f"{prefix}/pong", **publisher_qos())

        def on_ping(sample) -> None:
            pub.put(sample.payload.to_bytes()[:8] + reply[8:])

        def on_query(query) -> None:
            with query:
                query.reply(f"{prefix}/query", reply)

        sub = session.declare_subscriber(f"{prefix}/ping", on_ping)
        queryable = session.declare_queryable(f"{prefix}/query", on_query)
        print(json.dumps({"event": "ready", "endpoint": endpoint}), flush=True)
        stop.wait(duration)
        del sub, queryable


def zenoh_round_trip(
    endpoint: str,
    count: int = 1000,
    prefix: str = ECHO_PREFIX,
    gap_s: float = 0.001,
    timeout: float = 30.0,
) -> dict[str, Any]:
    """Round trips (ms) against :func:`echo` on ``endpoint``: pub/sub ping-pong (68 bytes
    out, 80 back) and request/reply, ``count`` each, one every ``gap_s``."""
    import zenoh

    from deploy.protocol import OBS_SIZE
    from deploy.transport import publisher_qos, session_config

    got = threading.Event()
    want = [-1]

    def on_pong(sample) -> None:
        if int.from_bytes(sample.payload.to_bytes()[:8], "little") == want[0]:
            got.set()

    pub_rtt, query_rtt, lost = [], [], 0
    with zenoh.open(session_config(connect=[endpoint])) as session:
        sub = session.declare_subscriber(f"{prefix}/pong", on_pong)
        pub = session.declare_publisher(f"{prefix}/ping", **publisher_qos())
        body = bytes(OBS_SIZE - 8)
        # Wait for the route (the connect retries in the background).
        end, i = time.monotonic() + timeout, 0
        while True:
            i += 1
            want[0] = i
            got.clear()
            pub.put(i.to_bytes(8, "little") + body)
            if got.wait(0.1):
                break
            if time.monotonic() > end:
                raise RuntimeError(f"no pong from the echo peer on {endpoint}")
        for _ in range(20):  # warm up
            list(session.get(f"{prefix}/query", timeout=2.0))
        for k in range(count):
            i += 1
            want[0] = i
            got.clear()
            t0 = time.perf_counter_ns()
            pub.put(i.to_bytes(8, "little") + body)
            if got.wait(1.0):
                pub_rtt.append((time.perf_counter_ns() - t0) / 1e6)
            else:
                lost += 1
            time.sleep(gap_s)
            t0 = time.perf_counter_ns()
            replies = [r for r in session.get(f"{prefix}/query", timeout=1.0) if r.ok]
            if replies:
                query_rtt.append((time.perf_counter_ns() - t0) / 1e6)
            else:
                lost += 1
            if k + 1 < count:
                time.sleep(gap_s)
        del sub
    return {
        "pubsub_rtt_ms": _percentiles(pub_rtt),
        "query_rtt_ms": _percentiles(query_rtt),
        "lost": lost,
    }


def _make_checkpoint(path: Path) -> Path:
    from actors.agents import env_spaces_meta, maze_agent_config
    from learner import Agent, save_checkpoint

    save_checkpoint(path, Agent(maze_agent_config()), env_spaces_meta())
    return path


def bench_deploy(
    duration: float = 60.0,
    *,
    policy_rate: float = 10.0,
    layer: bool = True,
    ping_count: int = 1000,
    checkpoint: str | os.PathLike[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
    start_timeout: float = 120.0,
) -> dict[str, Any]:
    """Run ``serve`` + ``control`` for ``duration`` s and measure the timing (module doc).

    ``checkpoint``: a checkpoint directory to serve (default: an untrained agent saved into
    a temporary directory). ``out_dir``: where the processes' logs, the summary and the raw
    timing .npz go (default: a temporary directory, removed). Returns a dict with
    ``duration_s``, ``policy_rate_hz``, ``layer``, ``ticks``, ``ticks_per_s``,
    ``missed_deadlines``, ``missed_share``, ``tick_period_ms``, ``period_error_ms``,
    ``obs_to_action_ms``, ``action_age_ms``, ``inference_ms`` (``t_send - t_recv``),
    ``policy_inference_ms`` (the policy alone; each ``n``/``p50``/``p99``/``max``),
    ``inference_engine`` (the server's ``inference``: ``numpy`` or why torch), ``zenoh``
    (``pubsub_rtt_ms``, ``query_rtt_ms``, ``lost``), ``actions_applied``,
    ``observations_published``, ``hold_ticks``, ``dropped``, ``goals`` (name -> bool or None),
    ``goal_text``, ``machine`` (CPU count, 1-min load average before and after: the figures
    depend on what else runs) and ``control_summary`` (the controller's whole summary).
    Raises RuntimeError if a process fails.
    """
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration={duration} s must be > 0")
    if ping_count < 1:
        raise ValueError(f"ping_count={ping_count} must be >= 1")
    load_before = _loadavg()
    with contextlib.ExitStack() as stack:
        if out_dir is None:
            out = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench_deploy_")))
        else:
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
        ckpt = Path(checkpoint) if checkpoint is not None else _make_checkpoint(out / "ckpt")
        key = out / "deploy.key"
        if not key.exists():
            write_key(key)
        procs: list[PythonProcess] = []

        def stop_all() -> None:
            for p in reversed(procs):
                p.stop()

        stack.callback(stop_all)
        ep_server = f"tcp/127.0.0.1:{free_port()}"
        ep_echo = f"tcp/127.0.0.1:{free_port()}"
        server = _start_server(procs, out, ckpt, key, ep_server, start_timeout)
        # The bare round trip while the server idles (its start-up would load the CPUs).
        zenoh_rt = _bare_round_trip(procs, out, ep_echo, ping_count, start_timeout)
        summary, raw = _run_control(
            procs, out, ep_server, key, duration, policy_rate, layer, start_timeout
        )
        # The server's own record of the policy's time, printed when it stops.
        server.stop()
        stopped = _event(server.out.read_text(), "stopped")
    res = _result(duration, policy_rate, layer, summary, raw, zenoh_rt)
    res["policy_inference_ms"] = stopped.get("inference_ms", _percentiles([]))
    res["inference_engine"] = stopped.get("inference")
    _goals(res)
    res["machine"] = {
        "cpus": os.cpu_count(),
        "loadavg_1min_before": load_before,
        "loadavg_1min_after": _loadavg(),
    }
    return res


#: The deployment pair's command line (``serve`` and ``control``).
_DEPLOY_CLI = ["-m", "services.deploy_cli"]


def _start_server(
    procs: list[PythonProcess],
    out: Path,
    ckpt: Path,
    key: Path,
    endpoint: str,
    start_timeout: float,
) -> PythonProcess:
    """The policy server on `endpoint`, serving `ckpt` without reloads, once it is ready
    (added to `procs` first, so that it is stopped whatever happens)."""
    server = PythonProcess(
        [
            *_DEPLOY_CLI,
            "serve",
            "--checkpoint",
            str(ckpt),
            "--endpoint",
            endpoint,
            "--reload-s",
            "0",
            "--key",
            str(key),
        ],
        out,
        "serve",
    )
    procs.append(server)
    server.wait_for('"event": "ready"', start_timeout)
    return server


def _bare_round_trip(
    procs: list[PythonProcess], out: Path, endpoint: str, ping_count: int, start_timeout: float
) -> dict[str, Any]:
    """`zenoh_round_trip` against an echo subprocess on `endpoint`, stopped after it."""
    echo_p = PythonProcess(["-m", "bench.deploy", "--echo", endpoint], out, "echo")
    procs.append(echo_p)
    echo_p.wait_for('"event": "ready"', start_timeout)
    zenoh_rt = zenoh_round_trip(endpoint, ping_count)
    echo_p.stop()
    return zenoh_rt


def _run_control(
    procs: list[PythonProcess],
    out: Path,
    endpoint: str,
    key: Path,
    duration: float,
    policy_rate: float,
    layer: bool,
    start_timeout: float,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The control process against the server on `endpoint` for `duration` s; returns its
    summary and raw timing arrays (RuntimeError when it fails or does not end in time)."""
    summary_path, timing_path = out / "control.json", out / "timing.npz"
    ctl = PythonProcess(
        [
            *_DEPLOY_CLI,
            "control",
            "--endpoint",
            endpoint,
            "--duration",
            str(duration),
            "--policy-rate",
            str(policy_rate),
            "--layer",
            "on" if layer else "off",
            "--summary",
            str(summary_path),
            "--timing",
            str(timing_path),
            "--key",
            str(key),
        ],
        out,
        "control",
    )
    procs.append(ctl)
    try:
        rc = ctl.p.wait(timeout=duration + start_timeout)
    except subprocess.TimeoutExpired as e:
        raise RuntimeError(f"control did not end in time:\n{ctl.text()}") from e
    if rc != 0 or not summary_path.is_file():
        raise RuntimeError(f"control failed (rc={rc}):\n{ctl.text()}")
    summary = json.loads(summary_path.read_text())
    return summary, dict(np.load(timing_path))


def _event(text: str, name: str) -> dict[str, Any]:
    """The last JSON line of ``text`` with ``"event": name`` ({} if none)."""
    found: dict[str, Any] = {}
    for line in text.splitlines():
        if line.startswith("{") and f'"event": "{name}"' in line:
            with contextlib.suppress(ValueError):
                found = json.loads(line)
    return found


def _loadavg() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except (OSError, AttributeError):
        return None


def _result(
    duration: float,
    policy_rate: float,
    layer: bool,
    summary: dict[str, Any],
    raw: dict[str, np.ndarray],
    zenoh_rt: dict[str, Any],
) -> dict[str, Any]:
    period = raw["tick_period_ns"] / 1e6
    err = np.abs(period - 1.0)
    o2a = raw["obs_to_action_ns"] / 1e6
    res: dict[str, Any] = {
        "duration_s": float(duration),
        "policy_rate_hz": float(policy_rate),
        "layer": bool(layer),
        "ticks": summary["ticks"],
        "ticks_per_s": summary["ticks_per_s"],
        "missed_deadlines": summary["missed_deadlines"],
        "missed_share": summary["missed_share"],
        "tick_period_ms": _percentiles(period),
        "period_error_ms": _percentiles(err),
        "obs_to_action_ms": _percentiles(o2a),
        "action_age_ms": _percentiles(raw["action_age_us"] / 1e3),
        "inference_ms": _percentiles(raw["inference_ns"] / 1e6),
        **_breakdown(raw),
        **_tick_parts(raw),
        "zenoh": zenoh_rt,
        "actions_applied": summary["actions_applied"],
        "observations_published": summary["observations_published"],
        "hold_ticks": summary["hold_ticks"],
        "dropped": summary["dropped"],
        "control_summary": summary,
    }
    res["policy_inference_ms"] = _percentiles([])  # the server's figure, when there is one
    res["inference_engine"] = None
    _goals(res)
    return res


def _breakdown(raw: dict[str, np.ndarray]) -> dict[str, Any]:
    """Where observation-to-action goes, per applied action (both processes on this machine
    read one clock): ``obs_to_server_ms`` (published -> taken up by the server's serving
    thread) and ``server_to_applied_ms`` (sent by the server -> applied at a tick start: the
    way back and the wait for the tick). With ``inference_ms`` in between they add up to
    ``obs_to_action_ms``."""
    if "obs_to_server_ns" not in raw:
        return {"obs_to_server_ms": _percentiles([]), "server_to_applied_ms": _percentiles([])}
    to_server = raw["obs_to_server_ns"]
    back = raw["obs_to_action_ns"] - to_server - raw["inference_ns"]
    return {
        "obs_to_server_ms": _percentiles(to_server / 1e6),
        "server_to_applied_ms": _percentiles(back / 1e6),
    }


def _tick_parts(raw: dict[str, np.ndarray]) -> dict[str, Any]:
    """Where a tick's 1 ms goes: ``wake_late_ms``, how long after its release a tick started
    (the sleep's overshoot), and ``tick_work_ms``, its start to its end; with the 99.9th
    percentile (``p999``) and the ticks over 0.5 ms, the scale of a missed deadline."""
    out = {}
    for name, key in (("wake_late_ms", "wake_late_us"), ("tick_work_ms", "tick_work_us")):
        x = raw.get(key, np.zeros(0)) / 1e3
        stats = _percentiles(x)
        stats["p999"] = float(np.percentile(x, 99.9)) if x.size else None
        stats["over_0p5ms"] = int(np.count_nonzero(x > 0.5))
        out[name] = stats
    return out


def _goals(res: dict[str, Any]) -> None:
    """(Re)compute ``res["goals"]`` and ``res["goal_text"]`` from the figures in ``res``."""
    policy_period_ms = 1000.0 / res["policy_rate_hz"]
    o2a = res["obs_to_action_ms"]["p99"]
    rtt = res["zenoh"]["pubsub_rtt_ms"]["p99"]
    server = res["inference_ms"]["p99"]
    policy = res["policy_inference_ms"]["p99"]

    def at_most(value: float | None, limit: float | None) -> bool | None:
        return None if value is None or limit is None else bool(value <= limit)

    res["goals"] = {
        "missed_share_lt_1pct": (
            None if res["missed_share"] is None else bool(res["missed_share"] < 0.01)
        ),
        "period_error_p99_lt_0p5ms": (
            None
            if res["period_error_ms"]["p99"] is None
            else bool(res["period_error_ms"]["p99"] < 0.5)
        ),
        "obs_to_action_p99_within_2_periods": at_most(o2a, 2 * policy_period_ms),
        "policy_inference_p99_le_0p5ms": at_most(policy, POLICY_INFERENCE_P99_MS),
        "obs_to_action_p99_le_2x_rtt_plus_server": at_most(
            o2a, None if rtt is None or server is None else 2 * (rtt + server)
        ),
    }
    res["goal_text"] = dict(GOALS)


def _fmt(stats: dict[str, Any], keys=("p50", "p99", "max")) -> str:
    return "  ".join(
        f"{k} {stats[k]:8.3f}" if stats.get(k) is not None else f"{k}      n/a" for k in keys
    )


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.1f}"


def _num3(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def print_bench_deploy(result: dict[str, Any]) -> None:
    """A table of :func:`bench_deploy`'s result, the goals next to the figures."""
    g = result["goals"]

    def mark(name: str) -> str:
        ok = g[name]
        return f"[{'n/a' if ok is None else ('ok' if ok else 'MISSED')}: {GOALS[name]}]"

    period_ms = 1000.0 / result["policy_rate_hz"]
    rtt, server = result["zenoh"]["pubsub_rtt_ms"]["p99"], result["inference_ms"]["p99"]
    budget = None if rtt is None or server is None else 2 * (rtt + server)
    m = result.get("machine", {})
    cs = result.get("control_summary", {})
    ms = result["missed_share"]
    lines = [
        f"deploy bench: {result['duration_s']:g} s, policy {result['policy_rate_hz']:g} Hz "
        f"({period_ms:g} ms), layer {'on' if result['layer'] else 'off'}, "
        f"{result['ticks']} ticks ({result['ticks_per_s'] or 0:.1f}/s), "
        f"{result['actions_applied']} actions applied, {result['hold_ticks']} hold ticks, "
        f"dropped {result['dropped'] or {}}",
        f"  machine: {m.get('cpus')} CPUs, 1-min load average {_num(m.get('loadavg_1min_before'))}"
        f" before, {_num(m.get('loadavg_1min_after'))} after; messages "
        f"{(cs.get('auth') or {}).get('mode')}, loop {cs.get('realtime')}, memory "
        f"{cs.get('memory_lock')}, {cs.get('cpu_affinity')}",
        f"  tick period [ms]          {_fmt(result['tick_period_ms'])}",
        f"  period error [ms]         {_fmt(result['period_error_ms'])}  "
        f"{mark('period_error_p99_lt_0p5ms')}",
        f"  missed deadlines          {result['missed_deadlines']} "
        f"({100 * (ms or 0):.2f} %)  {mark('missed_share_lt_1pct')}",
        f"    wake late [ms]          {_fmt(result['wake_late_ms'])}  p99.9 "
        f"{_num3(result['wake_late_ms']['p999'])}, {result['wake_late_ms']['over_0p5ms']} "
        "over 0.5 ms (release -> tick start)",
        f"    tick work [ms]          {_fmt(result['tick_work_ms'])}  p99.9 "
        f"{_num3(result['tick_work_ms']['p999'])}, {result['tick_work_ms']['over_0p5ms']} "
        "over 0.5 ms (tick start -> end)",
        f"  obs -> action [ms]        {_fmt(result['obs_to_action_ms'])}  "
        f"{mark('obs_to_action_p99_within_2_periods')}",
        f"  obs -> action p99 budget  2 x (round trip p99 + server p99) = "
        f"{_num3(budget)} ms  {mark('obs_to_action_p99_le_2x_rtt_plus_server')}",
        f"    obs -> server [ms]      {_fmt(result['obs_to_server_ms'])}  (published -> taken up)",
        f"    server -> applied [ms]  {_fmt(result['server_to_applied_ms'])}  (sent -> applied "
        "at a tick)",
        f"  action age [ms]           {_fmt(result['action_age_ms'])}",
        f"  server t_send-t_recv [ms] {_fmt(result['inference_ms'])}  (MAC check, decoding, "
        "policy)",
        f"  policy inference [ms]     {_fmt(result['policy_inference_ms'])}  "
        f"{mark('policy_inference_p99_le_0p5ms')} ({result.get('inference_engine')})",
        f"  zenoh pub/sub RTT [ms]    {_fmt(result['zenoh']['pubsub_rtt_ms'])}  (bare, same "
        "session and publisher config)",
        f"  zenoh query RTT [ms]      {_fmt(result['zenoh']['query_rtt_ms'])}",
    ]
    print("\n".join(lines), flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.deploy")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--policy-rate", type=float, default=10.0)
    p.add_argument("--layer", choices=["on", "off"], default="on")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--out", default=None, help="keep logs, summary and timing.npz here")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the result")
    p.add_argument("--echo", default=None, metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.echo:
        echo(args.echo)
        return 0
    result = bench_deploy(
        args.duration,
        policy_rate=args.policy_rate,
        layer=args.layer == "on",
        checkpoint=args.checkpoint,
        out_dir=args.out,
    )
    print_bench_deploy(result)
    if args.json:
        Path(args.json).write_text(json.dumps(result, default=float, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
