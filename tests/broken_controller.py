"""`python tests/broken_controller.py BREAK [controller_node flags]`: controller_node with one
rule of docs/protocol.md broken on purpose, for tests/test_conformance.py (the kit must fail
exactly that rule's clause).

| BREAK | what the controller then does wrong | clause |
|---|---|---|
| no-hello | never sends HELLO | P-28 |
| echo-stamp | echoes each STATE's stamp + 1 | P-29 |
| changing-id | draws a new controller_id every 100 COMMANDs | P-29 |
| u-range | sends u = 1.5 in every 25th COMMAND | P-29 |
| unverified | uses STATEs without checking their tag | P-14 |
| no-standby | drives on while another controller owns the plant | P-31 |
| no-hold | keeps sending when STATEs stop | P-32 |
"""

from __future__ import annotations

import random
import struct
import sys
from typing import Any

from controller_node import cli
from controller_node.node import ControllerNode
from hil.conformance.frames import reseal
from hil.protocol import wire

BREAKS = ("no-hello", "echo-stamp", "changing-id", "u-range", "unverified", "no-standby",
          "no-hold")


def broken(name: str) -> type[ControllerNode]:
    class Broken(ControllerNode):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._sent = 0
            if name == "unverified":
                self.decoder = wire.Decoder(self.key, verify=False)
            if name == "no-hold":
                self.stale_ns = 1 << 62
            send = self.link.send

            def send_patched(frame: bytes) -> None:
                if frame[3] == wire.FrameType.COMMAND:
                    self._sent += 1
                    frame = self._patch(bytearray(frame))
                send(frame)
            self.link.send = send_patched  # type: ignore[method-assign]

        def _patch(self, b: bytearray) -> bytes:
            if name == "echo-stamp":
                struct.pack_into("<q", b, 40, struct.unpack_from("<q", b, 40)[0] + 1)
            elif name == "u-range" and self._sent % 25 == 0:
                struct.pack_into("<d", b, 24, 1.5)
            elif name == "changing-id" and self._sent % 100 == 0:
                self.controller_id = random.SystemRandom().randrange(1, 1 << 32)
                struct.pack_into("<I", b, 36, self.controller_id)
            else:
                return bytes(b)
            return reseal(b, self.key)

        def hello(self) -> None:
            if name != "no-hello":
                super().hello()

        def _ownership(self, sample: wire.State) -> None:
            if name != "no-standby":
                super()._ownership(sample)
            elif sample.status & wire.STATUS_WATCHDOG:
                self._track(sample)  # it still tracks the closed valve: only standby is gone

    return Broken


def main() -> int:
    name = sys.argv[1]
    if name not in BREAKS:
        print(f"unknown break {name!r}; one of {', '.join(BREAKS)}", file=sys.stderr)
        return 2
    cli.ControllerNode = broken(name)  # type: ignore[misc]
    return cli.main(sys.argv[2:])


if __name__ == "__main__":
    sys.exit(main())
