"""What a kit run is told: the target's endpoint, the key and the session's limits."""

from __future__ import annotations

from dataclasses import dataclass

from hil.conformance.links import RawLink, TcpRaw, ZenohRaw


@dataclass
class Options:
    transport: str                # tcp | zenoh
    listen: str | None            # the kit listens (the target connects)
    connect: str | None           # the kit connects (the target listens)
    key: bytes | None
    watchdog_s: float             # the target's (plant) or the kit's plant's (controller)
    owner_lapse_s: float
    echo_max_age_s: float
    duration_s: float = 3.0       # the driving phase (timing, tracking, bad frames)
    prefix: str = "hil/session"
    zenoh_mode: str = "peer"
    expect_position: float | None = None  # controller: the setpoint it should reach
    position_tolerance: float = 0.005
    wait_s: float = 15.0          # for the target to be there at all

    @property
    def endpoint(self) -> str:
        return self.listen or self.connect or ""

    def meta(self) -> dict[str, object]:
        return {"transport": self.transport, "target": self.endpoint
                + (" (kit listens)" if self.listen else ""),
                "key": "yes" if self.key else "no", "limits": {
                    "watchdog_s": self.watchdog_s, "owner_lapse_s": self.owner_lapse_s,
                    "echo_max_age_s": self.echo_max_age_s}, "duration_s": self.duration_s}


def open_raw(opts: Options, kit_role: str) -> RawLink:
    if opts.transport == "tcp":
        return TcpRaw(listen=opts.listen, connect=opts.connect)
    return ZenohRaw(kit_role, listen=opts.listen, connect=opts.connect, prefix=opts.prefix,
                    mode=opts.zenoh_mode)
