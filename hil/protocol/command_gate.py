"""Which COMMANDs a plant applies: the acceptance rules of docs/protocol.md (P-14 to P-22).

A decoded COMMAND (the decoder has checked framing, CRC, flags, tag, session and values) is
accepted only if, in this order:

1. its echo names a STATE this plant sent, seq and exact stamp (else `unknown_echo`);
2. that STATE is at most `echo_max_age` old (else `stale`);
3. the plant has no owner, or the command's `controller_id` is the owner (else `not_owner`);
4. a claim (no owner) after a release answers a STATE sent at or after the release, so the
   new owner computed it seeing the closed valve (else `early_claim`);
5. its seq is newer (RFC 1982) than the last seq applied from the same `controller_id`,
   remembered across watchdog trips and ownership lapses, and than any command already
   accepted from it in this tick (else `out_of_order`).

A command gives a round trip (its arrival minus the echoed stamp) when it passes rules 1-4 and
its (controller_id, seq) was never seen before: the accepted ones, and the ones rule 5 refuses
only because a newer command overtook them (`measured`). On a link that reorders, those are
the late draws of the delay: leaving them out would censor the distribution the plant
measures. A frame that fails rules 1-4, or repeats a seq (a replay), cannot move the
statistics. The newest accepted command of a tick is applied from that tick on.

Time limits (`hil.session.limits`): no accepted command for `watchdog` closes the valve (the owner
is kept, and its next command opens it again); for `owner_lapse` frees the plant.
"""

from __future__ import annotations

from collections import OrderedDict

from hil.protocol import wire

#: Refusals a healthy session makes by design, with what they mean: the live view and `hil replay`
#: count them apart from the rejections that say something is wrong.
BY_DESIGN = {
    "out_of_order": "superseded (a newer command was already applied: the link reorders, "
                    "P-21)",
}


def split_rejections(by_reason: dict[str, int]) -> tuple[dict[str, int], dict[str, int]]:
    """(the by-design refusals, every other rejection) of a count per reason."""
    return ({k: n for k, n in by_reason.items() if k in BY_DESIGN},
            {k: n for k, n in by_reason.items() if k not in BY_DESIGN})


RING = 1 << 14  # stamps of the last 16384 STATEs (8 s at 2 kHz): what an echo may refer to
# (controller_id, seq) of the last 16384 commands that passed rules 1-4: a repeat gives no
# round trip. 16384 commands outlast the echo age (P-18) at any rate below 29 kHz, so a replay
# old enough to have left this window is already `stale`.
SEEN = 1 << 14
_KNOWN_IDS = 1024  # controllers whose last applied seq is remembered


class CommandGate:
    """The plant's command rules, with the state they need.

    Parameters
    ----------
    watchdog_ns, owner_lapse_ns, echo_max_age_ns : int
        The limits (monotonic durations).
    """

    def __init__(self, *, watchdog_ns: int, owner_lapse_ns: int, echo_max_age_ns: int) -> None:
        self.watchdog_ns = int(watchdog_ns)
        self.owner_lapse_ns = int(owner_lapse_ns)
        self.echo_max_age_ns = int(echo_max_age_ns)
        # plain lists: indexing one costs tens of ns, a numpy scalar several hundred
        self._stamps = [0] * RING
        self._seqs = [0] * RING  # which seq each slot's stamp belongs to
        self.owner = 0            # controller_id whose commands the valve applies (0: none)
        self.free_since = 0       # seq of the first STATE that showed the plant released
        self.tripped = True       # no controller yet: the valve starts closed
        self.applied_seq = 0      # seq of the command being applied (0: none)
        self._last_seq: OrderedDict[int, int] = OrderedDict()  # controller_id -> last applied
        self._tick_seq: dict[int, int] = {}  # controller_id -> newest accepted this tick
        self._last_accept_ns: int | None = None
        self.claimed = False  # the last accepted command made its sender the owner
        self.measured = False  # the last command checked gives a round trip (see the module)
        self._seen_seq = [0] * SEEN
        self._seen_cid = [0] * SEEN

    # -- the plant's own samples -------------------------------------------------------------
    def sent(self, seq: int, stamp_ns: int) -> None:
        """A STATE went out: commands may echo it from now on."""
        self._stamps[seq % RING] = stamp_ns
        self._seqs[seq % RING] = seq

    def stamp_of(self, seq: int) -> int:
        """The stamp of the STATE `seq` sent (while it is among the last `RING`)."""
        return self._stamps[seq % RING]

    # -- one command -------------------------------------------------------------------------
    def check(self, cmd: wire.Command, now_wall_ns: int) -> str | None:
        """Apply the rules to a decoded COMMAND that arrived at `now_wall_ns`: the reason it
        is refused, or None if it is accepted (`claimed` then says whether accepting it made
        its sender the owner; `measured` whether it gives a round trip)."""
        self.claimed = self.measured = False
        i = cmd.echo_seq % RING
        if cmd.echo_seq == 0 or self._seqs[i] != cmd.echo_seq or \
                self._stamps[i] != cmd.echo_stamp_ns:
            return "unknown_echo"
        if now_wall_ns - cmd.echo_stamp_ns > self.echo_max_age_ns:
            return "stale"
        cid = cmd.controller_id
        claim = False
        if self.owner:
            if cid != self.owner:
                return "not_owner"
        else:
            if self.free_since and cmd.echo_seq != self.free_since and \
                    not wire.seq_newer(cmd.echo_seq, self.free_since):
                return "early_claim"
            claim = True
        j = cmd.seq % SEEN
        if self._seen_seq[j] != cmd.seq or self._seen_cid[j] != cid:
            self._seen_seq[j], self._seen_cid[j] = cmd.seq, cid
            self.measured = True
        last = self._tick_seq.get(cid, self._last_seq.get(cid))
        if last is not None and not wire.seq_newer(cmd.seq, last):
            return "out_of_order"
        self._tick_seq[cid] = cmd.seq
        if claim:  # at once: a second claimer in the same tick finds the plant owned
            self.owner = cid
            self.claimed = True
        return None

    def apply(self, cmd: wire.Command, now_mono_ns: int) -> bool:
        """Apply the tick's newest accepted command; True if it opened a tripped valve."""
        cid = cmd.controller_id
        self.owner = cid
        self.applied_seq = cmd.seq
        self._last_seq[cid] = cmd.seq
        self._last_seq.move_to_end(cid)
        if len(self._last_seq) > _KNOWN_IDS:
            self._last_seq.popitem(last=False)
        self._last_accept_ns = now_mono_ns
        cleared, self.tripped = self.tripped, False
        return cleared

    def end_receive(self) -> None:
        """The tick's receiving is over: per-tick state starts afresh."""
        if self._tick_seq:
            self._tick_seq.clear()

    # -- the clock ---------------------------------------------------------------------------
    def silence_ns(self, now_mono_ns: int) -> int | None:
        """Time since the last accepted command (None before the first)."""
        return None if self._last_accept_ns is None else now_mono_ns - self._last_accept_ns

    def expire(self, now_mono_ns: int, next_seq: int) -> tuple[bool, int]:
        """Run the two timers. Returns (the watchdog tripped now, the owner released now (its
        id, else 0)); `next_seq` is the seq of the STATE this tick will send."""
        quiet = self.silence_ns(now_mono_ns)
        if quiet is None:
            return False, 0
        tripped = False
        if quiet > self.watchdog_ns and not self.tripped:
            self.tripped = tripped = True
        released = 0
        if quiet > self.owner_lapse_ns and self.owner:
            released, self.owner = self.owner, 0
            self.free_since = next_seq  # this tick's STATE is the first to show it free
        return tripped, released
