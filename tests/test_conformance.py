"""`hil conformance` against real targets: the Python nodes, the C reference plant, and
broken peers (each `--break` switch of targets/c/example_plant, and the broken controllers of
tests/broken_controller.py), over real sockets and zenoh sessions on loopback.

A conforming target must pass every clause; a broken one must fail exactly the clause its
switch breaks, and no other. Targets run with short limits (watchdog, owner lapse, echo age)
that the kit is told too, so that each run takes seconds; the kit's own time margins derive
from those limits (docs/targets.md).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers import Node
from test_c_target import Plant, build

from hil.conformance.clauses import CLAUSES
from hil.conformance.options import Options
from hil.conformance.plant import run_plant
from hil.conformance.report import Report
from hil.link import free_tcp_port
from hil.session import limits
from hil.session.config import load_session

ROOT = Path(__file__).resolve().parents[1]
KEY = secrets.token_hex(32)
ENV = dict(os.environ, HIL_KEY=KEY)
# short limits, the same on the target and the kit (plant_node has no echo age flag: the kit
# keeps the derived 0.555 s for it)
FAST = {"watchdog": "0.1", "owner-lapse": "0.3"}
C_FAST = {"watchdog": "0.05", "owner-lapse": "0.25", "echo-max-age": "0.2"}


def flags(limits: dict[str, str], *only: str) -> list[str]:
    return [x for k, v in limits.items() if not only or k in only for x in (f"--{k}", v)]


def kit(role: str, *args: str, timeout_s: float = 90.0) -> tuple[int, dict, str]:
    """`hil conformance ROLE ARGS --json FILE` as a process: exit code, report, table."""
    out = Path(os.environ.get("PYTEST_TMP", "/tmp")) / f"conf-{os.getpid()}-{time.time_ns()}"
    run = subprocess.run([sys.executable, "-m", "hil", "conformance", role, *args,
                          "--json", str(out)], capture_output=True, text=True, env=ENV,
                         timeout=timeout_s)
    try:
        report = json.loads(out.read_text()) if out.exists() else {}
    finally:
        out.unlink(missing_ok=True)
    return run.returncode, report, run.stdout + run.stderr


def verdicts(report: dict) -> dict[str, str]:
    return {r["clause"]: r["verdict"] for r in report["rows"]}


def failed(report: dict) -> set[str]:
    return {c for c, v in verdicts(report).items() if v == "fail"}


def assert_conforms(rc: int, report: dict, text: str, *passing: str) -> None:
    assert rc == 0 and report.get("passed"), text
    v = verdicts(report)
    assert all(v[c] == "pass" for c in passing), {c: v[c] for c in passing}


# --- the clause ids ----------------------------------------------------------------------------

def test_the_kit_reports_exactly_the_clauses_of_the_protocol_doc() -> None:
    text = (ROOT / "docs" / "protocol.md").read_text()
    ids = re.findall(r"\*\*(P-\d+) ", text)
    assert ids == [f"P-{i}" for i in range(1, len(ids) + 1)], "clauses missing or repeated"
    assert list(CLAUSES) == ids
    for role in ("plant", "controller"):
        assert [r["clause"] for r in Report(role, {}).as_dict()["rows"]] == ids


def test_a_target_that_is_not_there_is_a_clear_error() -> None:
    port = free_tcp_port()
    rc, report, text = kit("plant", "--transport", "tcp", "--connect", f"127.0.0.1:{port}",
                           "--wait", "0.5")
    assert rc == 2 and "no tcp target at" in text and "Traceback" not in text


# --- the Python plant -----------------------------------------------------------------------

def plant_node(*args: str) -> Node:
    return Node(["plant_node", "--duration", "40", *args], env=ENV)


@pytest.mark.slow
def test_plant_node_conforms_over_tcp_with_the_derived_limits() -> None:
    port = free_tcp_port()
    plant = plant_node("--transport", "tcp", "--listen", f"127.0.0.1:{port}").ready()
    try:
        rc, report, text = kit("plant", "--transport", "tcp", "--connect", f"127.0.0.1:{port}",
                               "--duration", "1.5")
    finally:
        plant.stop()
    assert_conforms(rc, report, text, "P-6", "P-9", "P-14", "P-20", "P-22", "P-23", "P-24",
                    "P-25", "P-26", "P-27")
    # the session's derived value (the paper's link: 0.196 s), not a round number
    assert report["limits"]["watchdog_s"] == limits.watchdog_s(load_session(env={})) == 0.196


@pytest.mark.slow
def test_plant_node_conforms_as_a_tcp_client() -> None:
    port = free_tcp_port()
    ep = f"127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "conformance", "plant",
                             "--transport", "tcp", "--listen", ep, "--duration", "1.5",
                             "--json", "-", *flags(FAST, "watchdog", "owner-lapse")],
                            stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)
    plant = None
    try:
        time.sleep(0.5)  # the kit listens first; the plant retries anyway
        plant = plant_node("--transport", "tcp", "--connect", ep, *flags(FAST))
        out, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
        if plant is not None:
            plant.stop()
    report = json.loads(out[out.index("\n{") + 1:])
    assert_conforms(proc.returncode, report, out + err, "P-22", "P-23", "P-24", "P-26")
    assert verdicts(report)["P-27"] == "n/a"  # the target is the TCP client


@pytest.mark.slow
def test_plant_node_conforms_over_zenoh() -> None:
    port = free_tcp_port()
    prefix = f"conf{port}/s"
    plant = plant_node("--transport", "zenoh", "--listen", f"tcp/127.0.0.1:{port}", "--prefix",
                       prefix, *flags(FAST, "watchdog", "owner-lapse")).ready()
    try:
        rc, report, text = kit("plant", "--transport", "zenoh", "--connect",
                               f"tcp/127.0.0.1:{port}", "--prefix", prefix, "--duration", "1.5",
                               *flags(FAST, "watchdog", "owner-lapse"))
    finally:
        plant.stop()
    assert_conforms(rc, report, text, "P-7", "P-8", "P-22", "P-23", "P-24")
    assert verdicts(report)["P-6"] == "n/a"


# --- the C reference plant and its --break switches ------------------------------------------

@pytest.fixture(scope="module")
def c_plant(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build(tmp_path_factory.mktemp("conformance"), "example_plant", "example_plant.c",
                 "hil_wire.c")


def options(**kw: object) -> Options:
    values: dict[str, object] = dict(transport="tcp", listen=None, connect=None,
                                     key=bytes.fromhex(KEY), watchdog_s=0.05,
                                     owner_lapse_s=0.25, echo_max_age_s=0.2, duration_s=1.0)
    values.update(kw)
    return Options(**values)  # type: ignore[arg-type]


@pytest.mark.slow
def test_the_c_plant_conforms_as_a_tcp_server(c_plant: Path) -> None:
    plant = Plant(c_plant, "--listen", "127.0.0.1:0", *flags(C_FAST), key=KEY)
    try:
        rc, report, text = kit("plant", "--transport", "tcp", "--connect", plant.endpoint,
                               "--duration", "1", *flags(C_FAST))
    finally:
        plant.kill()
    assert_conforms(rc, report, text, "P-22", "P-23", "P-24", "P-26", "P-27")
    print(text)


@pytest.mark.slow
def test_the_c_plant_conforms_as_a_tcp_client(c_plant: Path) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    plant = Plant(c_plant, "--connect", ep, *flags(C_FAST), key=KEY)  # retries until we listen
    try:
        report = run_plant(options(listen=ep))
    finally:
        plant.kill()
    assert report.passed, report.table()
    assert report.rows["P-27"].verdict == "n/a"


# switch -> the one clause the kit must fail
BREAKS = {"crc": "P-12", "auth": "P-14", "session": "P-15", "forged-echo": "P-17",
          "stale-echo": "P-18", "owner": "P-19", "early-claim": "P-20", "seq": "P-21",
          "value": "P-16", "version": "P-9", "watchdog": "P-23", "admission": "P-27",
          "framing": "P-6", "hello": "P-26", "period": "P-25", "apply": "P-22", "lapse": "P-24",
          "size": "P-11", "flags": "P-13"}


def test_every_break_switch_is_mapped(c_plant: Path) -> None:
    run = subprocess.run([str(c_plant), "--help"], capture_output=True, text=True, timeout=10)
    assert sorted(run.stderr.split("RULE:")[1].split()) == sorted(BREAKS)


@pytest.mark.slow
@pytest.mark.parametrize("rule", sorted(BREAKS))
def test_the_kit_fails_exactly_the_clause_a_switch_breaks(c_plant: Path, rule: str) -> None:
    plant = Plant(c_plant, "--listen", "127.0.0.1:0", *flags(C_FAST), "--break", rule, key=KEY)
    try:
        report = run_plant(options(connect=plant.endpoint))
    finally:
        plant.kill()
    assert {c for c, r in report.rows.items() if r.verdict == "fail"} == {BREAKS[rule]}, \
        report.table()


# --- the Python controller and broken ones ---------------------------------------------------

CONTROLLER_ENV = dict(ENV, HIL_CONTROLLER_STALE_S="0.1")  # its hold time: the kit's --watchdog


def controller(*args: str, broken: str | None = None) -> subprocess.Popen[str]:
    argv = [sys.executable, *(
        [str(ROOT / "tests" / "broken_controller.py"), broken] if broken else
        ["-m", "controller_node"]), "--duration", "40", "--profile", "const:0.1", *args]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env=CONTROLLER_ENV)


@pytest.fixture
def stop() -> Iterator[list[subprocess.Popen[str]]]:
    procs: list[subprocess.Popen[str]] = []
    yield procs
    for p in procs:
        p.kill()
        p.wait(timeout=10)


KIT_FAST = ["--watchdog", "0.1", "--owner-lapse", "0.2"]


@pytest.mark.slow
@pytest.mark.parametrize("side", ["tcp-connects", "tcp-listens", "zenoh"])
def test_controller_node_conforms(side: str, stop: list[subprocess.Popen[str]]) -> None:
    port = free_tcp_port()
    track = ["--expect-position", "0.1", "--duration", "2.5", *KIT_FAST]
    if side == "tcp-listens":
        node = Node(["controller_node", "--transport", "tcp", "--listen", f"127.0.0.1:{port}",
                     "--duration", "40", "--profile", "const:0.1"], env=CONTROLLER_ENV).ready()
        try:
            rc, report, text = kit("controller", "--transport", "tcp", "--connect",
                                   f"127.0.0.1:{port}", *track)
        finally:
            node.stop()
        assert_conforms(rc, report, text, "P-27", "P-28", "P-29", "P-31", "P-32")
        return
    transport = "tcp" if side == "tcp-connects" else "zenoh"
    ep = f"127.0.0.1:{port}" if transport == "tcp" else f"tcp/127.0.0.1:{port}"
    stop.append(controller("--transport", transport, "--connect", ep, "--prefix", f"c{port}"))
    rc, report, text = kit("controller", "--transport", transport, "--listen", ep, "--prefix",
                           f"c{port}", *track)
    assert_conforms(rc, report, text, "P-9", "P-28", "P-29", "P-30", "P-31", "P-32")
    # the kit's cylinder followed the controller to the set-point (the evidence, from the JSON:
    # the table folds it at any word)
    p29 = next(r for r in report["rows"] if r["clause"] == "P-29")
    tracking = [c for c in p29["checks"] if c["text"].startswith("tracking:")]
    assert len(tracking) == 1 and tracking[0]["ok"], p29
    position = float(re.match(r"tracking: the cylinder at (\S+) m", tracking[0]["text"])[1])
    assert abs(position - 0.1) <= 0.005, tracking[0]["text"]  # the kit's default tolerance


BROKEN_CONTROLLERS = {"no-hello": "P-28", "echo-stamp": "P-29", "changing-id": "P-29",
                      "u-range": "P-29", "unverified": "P-14", "no-standby": "P-31",
                      "no-hold": "P-32"}


@pytest.mark.slow
@pytest.mark.parametrize("broken", sorted(BROKEN_CONTROLLERS))
def test_the_kit_fails_exactly_the_clause_a_broken_controller_breaks(
        broken: str, stop: list[subprocess.Popen[str]]) -> None:
    ep = f"127.0.0.1:{free_tcp_port()}"
    stop.append(controller("--transport", "tcp", "--connect", ep, broken=broken))
    rc, report, text = kit("controller", "--transport", "tcp", "--listen", ep, "--duration",
                           "1.5", *KIT_FAST)
    assert rc == 1 and failed(report) == {BROKEN_CONTROLLERS[broken]}, text
