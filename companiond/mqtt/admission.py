"""Admission of ordinary commands: a token bucket per sender under a ceiling for all."""

from __future__ import annotations

from collections import OrderedDict

from companiond.config import MqttConfig

# Senders remembered at once; a new sender past this replaces the longest idle one.
SENDER_BUCKETS = 256


class TokenBucket:
    """`rate_hz` sustained, `burst` at once."""

    def __init__(self, rate_hz: float, burst: int) -> None:
        self.rate_hz = rate_hz
        self.burst = float(burst)
        self._tokens = float(burst)
        self._last: float | None = None

    def take(self, now: float) -> bool:
        """Take one token if there is one."""
        if self._last is not None:
            self._tokens = min(self.burst, self._tokens + (now - self._last) * self.rate_hz)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False

    def give_back(self) -> None:
        """Return the token just taken (another bucket refused the command)."""
        self._tokens = min(self.burst, self._tokens + 1.0)


class Admission:
    """One token bucket per sender, all under a ceiling bucket that no one sender can fill.

    A sender is the topic level after `cmd/by/`: the example broker ACL lets each account
    write only `cmd/by/<its username>`, so there the name is the broker's, not the sender's
    word. Everything on plain `cmd` is one sender, "".
    """

    def __init__(self, cfg: MqttConfig) -> None:
        self.cfg = cfg
        self._rate, self._burst = cfg.command_rate_hz, cfg.command_burst
        self.ceiling = TokenBucket(cfg.command_total_rate_hz, cfg.command_total_burst)
        self._senders: OrderedDict[str, TokenBucket] = OrderedDict()

    def take(self, sender: str, now: float) -> str | None:
        """None when admitted; else which limit refused it ("sender" or "ceiling")."""
        bucket = self._senders.get(sender)
        if bucket is None:
            bucket = self._senders[sender] = TokenBucket(self._rate, self._burst)
            while len(self._senders) > SENDER_BUCKETS:
                self._senders.popitem(last=False)
        self._senders.move_to_end(sender)
        if not bucket.take(now):
            return "sender"
        if not self.ceiling.take(now):
            bucket.give_back()
            return "ceiling"
        return None

    def why(self, refused: str, sender: str, cmd_topic: str) -> str:
        """The `rate_limited` message for a refusal by `refused` ("sender" or "ceiling")."""
        cfg = self.cfg
        who = f"sender {sender!r}" if sender else f"senders on {cmd_topic}"
        why = (
            f"more than {cfg.command_rate_hz:g} commands a second from {who} "
            f"(burst {cfg.command_burst}; mqtt.command_rate_hz, mqtt.command_burst)"
            if refused == "sender"
            else f"more than {cfg.command_total_rate_hz:g} commands a second from all "
            f"senders (burst {cfg.command_total_burst}; mqtt.command_total_rate_hz, "
            "mqtt.command_total_burst)"
        )
        return why + "; try again shortly"
