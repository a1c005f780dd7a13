"""Deployment: the policy server and the 1 kHz passivity-filtered control process over Zenoh.

* :mod:`deploy.protocol`   -- key expressions and the versioned binary payload layout
* :mod:`deploy.transport`  -- Zenoh session configuration (loopback TCP, no multicast)
* :mod:`deploy.server`     -- ``passive-rl serve``: the whole agent behind a subscriber
* :mod:`deploy.controller` -- ``passive-rl control``: real-time simulated robot, hold rule
* :mod:`deploy.core`       -- the control process's simulated robot, one tick at a time
* :mod:`deploy.gate`       -- which action payloads the control loop may apply
* :mod:`deploy.ticklog`    -- the control loop's counters and timing samples
* :mod:`deploy.realtime`   -- SCHED_FIFO, locked memory, CPU pinning, a paused collector
* :mod:`deploy.recording`  -- batched Rerun recording of the energy traces

Submodules import their heavy dependencies (torch, MuJoCo, Zenoh, Rerun) lazily.
"""
