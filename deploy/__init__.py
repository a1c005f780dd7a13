"""Deployment: the policy server and the 1 kHz passivity-filtered control process over Zenoh.

* :mod:`deploy.protocol`   -- key expressions and the versioned binary payload layout
* :mod:`deploy.transport`  -- Zenoh session configuration (loopback TCP, no multicast)
* :mod:`deploy.server`     -- ``passive-rl serve``: the whole agent behind a subscriber
* :mod:`deploy.controller` -- ``passive-rl control``: real-time simulated robot, hold rule
* :mod:`deploy.recording`  -- batched Rerun recording of the energy traces

Submodules import their heavy dependencies (torch, MuJoCo, Zenoh, Rerun) lazily.
"""
