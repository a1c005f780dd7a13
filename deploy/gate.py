"""The control loop's action gate (``deploy.controller``): which action payloads may be applied.

Beyond the protocol's checks (size, format, MAC; ``deploy.protocol``) an action must answer an
observation this run published, of the current episode, be newer than the last one accepted
and not too old; every payload refused is counted by reason (the summary's ``dropped``).
"""

from __future__ import annotations

from collections import Counter, OrderedDict

from deploy import protocol


class ActionGate:
    """Decides whether an action payload may be applied; counts every drop by reason.

    Beyond the protocol checks (size, format, MAC under ``auth``), an action must answer an
    observation this controller published (same ``stream``, ``seq`` and ``t_obs_ns``; the last
    ``memory`` are remembered), of the current episode, for a ``seq`` above the last accepted
    one (a second copy of an accepted action is a ``replay``, an older one ``out_of_order``),
    and not be older than ``max_age_ns`` on arrival.
    """

    def __init__(
        self,
        max_age_ns: int,
        memory: int = 64,
        *,
        auth: protocol.MessageAuth = protocol.NO_AUTH,
        stream: int = 0,
    ) -> None:
        self.max_age_ns = int(max_age_ns)
        self.memory = memory
        self.auth = auth
        self.stream = stream
        self.published: OrderedDict[int, int] = OrderedDict()
        self.accepted: OrderedDict[int, None] = OrderedDict()
        self.episode = 0
        self.last_seq = -1
        self.dropped: Counter[str] = Counter()

    def publish(self, seq: int, t_obs_ns: int) -> None:
        self.published[seq] = t_obs_ns
        while len(self.published) > self.memory:
            self.published.popitem(last=False)

    def new_episode(self, episode: int) -> None:
        self.episode = episode

    def oversized(self, n_bytes: int) -> bool:
        """Count and refuse a payload by its size alone (before it is copied out of Zenoh)."""
        if n_bytes > protocol.MAX_PAYLOAD:
            self.dropped["oversized"] += 1
            return True
        return False

    def offer(self, payload: bytes, now_ns: int) -> protocol.Action | None:
        if self.oversized(len(payload)):
            return None
        try:
            act = protocol.decode_action(payload, self.auth)
        except protocol.ProtocolError as e:
            self.dropped[e.reason] += 1
            return None
        if act.stream != self.stream or self.published.get(act.seq) != act.t_obs_ns:
            self.dropped["unknown_seq"] += 1
            return None
        if act.episode != self.episode:
            self.dropped["wrong_episode"] += 1
            return None
        if act.seq <= self.last_seq:
            self.dropped["replay" if act.seq in self.accepted else "out_of_order"] += 1
            return None
        if now_ns - act.t_obs_ns > self.max_age_ns:
            self.dropped["stale"] += 1
            return None
        self.last_seq = act.seq
        self.accepted[act.seq] = None
        while len(self.accepted) > self.memory:
            self.accepted.popitem(last=False)
        return act
