"""Session configuration layers (defaults < file < environment < flags) and the Ticker."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.core.clock import FakeClock
from hil.core.errors import ConfigError
from hil.core.rt import Ticker
from hil.session.config import DEFAULTS, link_options, load_session
from hil.session.keys import session_key


def test_defaults_reproduce_the_paper() -> None:
    s = load_session(None, env={})
    assert s["plant.tick_s"] == 0.0005 and s["controller.period_s"] == 0.01
    assert s["netem.delay"].startswith("gamma:")
    assert s["plant.watchdog_s"] == "auto"  # derived from the delay model (test_limits.py)


def test_layers_later_wins_and_sources_are_kept(tmp_path: Path) -> None:
    f = tmp_path / "s.toml"
    f.write_text('[session]\nduration_s = 12\nseed = 4\n[link]\ntransport = "tcp"\n')
    s = load_session(f, env={"HIL_SEED": "9", "HIL_PLANT_WATCHDOG_S": "0.2",
                             "HIL_CONTROLLER_ANTIWINDUP": "false", "UNRELATED": "x"},
                     overrides={"session.seed": 11, "session.duration_s": None})
    assert s["session.duration_s"] == 12.0 and s.sources["session.duration_s"] == str(f)
    assert s["session.seed"] == 11 and s.sources["session.seed"] == "flag"
    assert s["plant.watchdog_s"] == "0.2"
    assert s.sources["plant.watchdog_s"] == "$HIL_PLANT_WATCHDOG_S"
    assert s["controller.antiwindup"] is False
    assert s["link.transport"] == "tcp"


@pytest.mark.parametrize(("text", "match"), [
    ("[plant]\ntick_s = 'fast'\n", "plant.tick_s must be a number"),
    ("[plant]\nticks = 1\n", "unknown configuration key 'plant.ticks'"),
    ("[link]\ntransport = 'carrier-pigeon'\n", "link.transport"),
    ("[session]\nduration_s = -1\n", r"session.duration_s \(.*bad.toml\) must be >= 0"),
    ("[link]\nzenoh_congestion = 'sometimes'\n", "link.zenoh_congestion must be"),
    ("plant = 3\n", "must be a \\[section\\]"),
    ("[plant\n", "not valid TOML"),
])
def test_bad_files_are_clear_errors(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_session(f, env={})


def test_zenoh_options_reach_the_link() -> None:
    s = load_session(None, env={"HIL_LINK_ZENOH_CONGESTION": "block"})
    assert link_options(s) == {"prefix": "hil/session", "mode": "peer",
                               "congestion_control": "block", "config": None}
    assert link_options(load_session(None, env={"HIL_TRANSPORT": "tcp"})) == {}


def test_bad_flag_values_name_the_flag() -> None:
    with pytest.raises(ConfigError, match="^--duration must be >= 0 s, got -5$"):
        load_session(env={}, overrides={"session.duration_s": -5})
    with pytest.raises(ConfigError, match="^--seed: must be an integer"):
        load_session(env={}, overrides={"session.seed": "x"})


def test_an_empty_variable_is_not_set() -> None:
    assert load_session(env={"HIL_DELAY": ""})["netem.delay"] == DEFAULTS["netem"]["delay"]


def test_bad_environment_values_name_the_variable() -> None:
    with pytest.raises(ConfigError, match=r"\$HIL_DURATION.*session.duration_s"):
        load_session(None, env={"HIL_DURATION": "soon"})


def test_every_default_has_a_type_the_coercion_knows() -> None:
    for section, table in DEFAULTS.items():
        for key, value in table.items():
            assert isinstance(value, bool | int | float | str), f"{section}.{key}"


def test_session_key_is_hex_of_at_least_16_bytes() -> None:
    assert session_key(load_session(None, env={})) is None
    assert session_key(load_session(None, env={"HIL_KEY": "ab" * 16})) == bytes([0xAB] * 16)
    with pytest.raises(ConfigError, match="hex"):
        session_key(load_session(None, env={"HIL_KEY": "zz"}))
    with pytest.raises(ConfigError, match="16 bytes"):
        session_key(load_session(None, env={"HIL_KEY": "abcd"}))


def test_session_key_from_a_file_and_never_in_the_recorded_config(tmp_path: Path) -> None:
    f = tmp_path / "session.key"
    f.write_text("cd" * 32 + "\n")
    session = load_session(None, env={"HIL_KEY_FILE": str(f)})
    assert session_key(session) == bytes([0xCD] * 32)
    with pytest.raises(ConfigError, match="not both"):
        session_key(load_session(None, env={"HIL_KEY_FILE": str(f), "HIL_KEY": "ab" * 16}))
    with pytest.raises(ConfigError, match="cannot read"):
        session_key(load_session(None, env={"HIL_KEY_FILE": str(tmp_path / "none")}))
    f.write_text("")
    with pytest.raises(ConfigError, match="empty"):
        session_key(session)
    keyed = load_session(None, env={"HIL_KEY": "ab" * 16})
    assert "ab" * 16 not in json.dumps(keyed.to_dict())
    assert keyed["session.key"] == "ab" * 16  # redacted only where it is written out


def test_ticker_keeps_absolute_deadlines_and_skips_missed_ones() -> None:
    clock = FakeClock()
    ticker = Ticker(500_000, clock)
    first = ticker.wait()
    assert first.deadline_ns == 500_000 and first.lateness_ns == 0
    clock.advance(1_700_000)  # the loop body took 1.7 ms: the 1.0 and 1.5 ms deadlines passed
    late = ticker.wait()
    assert late.skipped == 2 and late.deadline_ns == 2_000_000 and late.lateness_ns == 200_000
    assert ticker.wait().deadline_ns == 2_500_000  # back on the original grid, no drift
    assert ticker.skipped_total == 2


def test_histogram_percentiles_mean_and_max_in_fixed_memory() -> None:
    import numpy as np

    from hil.core.rt import Histogram

    rng = np.random.default_rng(2)
    values = np.concatenate([rng.integers(0, 9_000_000, 20_000),     # below 10 ms: 1 µs bins
                             rng.integers(10_000_000, 2_000_000_000, 500)])
    h = Histogram()
    for v in values:
        h.add(int(v))
    assert h.count == len(values) and h.max_ns == values.max()
    assert h.mean_ns == values.mean()
    ordered = np.sort(values)
    for q in (50, 90, 99, 99.9):
        exact_ns = ordered[int(q / 100 * len(values))]  # the order statistic at that rank
        step_ns = 1_000 if exact_ns < 10_000_000 else 1_000_000
        assert 0 <= h.percentile_us(q) * 1e3 - exact_ns <= step_ns  # its bin's upper edge
    assert len(h.bins) == 20_001 and Histogram().percentile_us(50) is None


def test_clock_offset_moves_the_wall_clock_only() -> None:
    import time

    from hil.session.config import node_clock

    assert node_clock(load_session(None, env={})).offset_ns == 0
    session = load_session(None, env={"HIL_CLOCK_OFFSET_S": "5"})  # the generic rule
    assert session["clock.offset_s"] == 5.0 and session.sources["clock.offset_s"] == \
        "$HIL_CLOCK_OFFSET_S"
    clock = node_clock(session)
    before = time.time_ns()
    wall, mono = clock.wall_ns(), clock.monotonic_ns()
    after = time.time_ns()
    assert before + 5_000_000_000 <= wall <= after + 5_000_000_000
    assert abs(mono - time.monotonic_ns()) < 1_000_000_000  # monotonic time untouched
    t0 = time.monotonic_ns()
    clock.sleep_until_ns(t0 + 2_000_000)  # sleeps on monotonic time: 2 ms, not 5 s
    assert time.monotonic_ns() - t0 < 1_000_000_000
    with pytest.raises(ConfigError, match="clock.offset_s"):
        load_session(None, env={"HIL_CLOCK_OFFSET_S": "late"})
