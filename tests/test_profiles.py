"""Reference profiles: values, canonical specs, validation, range checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.core.errors import ConfigError
from hil.law.profiles import (
    DEFAULT_PROFILE_SPEC,
    CsvProfile,
    SquareProfile,
    parse_profile,
)

STROKE = 0.2


def test_default_is_the_papers_square_pulse() -> None:
    ref = parse_profile(DEFAULT_PROFILE_SPEC)
    assert isinstance(ref, SquareProfile)
    assert ref.spec == "square:amplitude=0.1,offset=0.05,start=0.5,width=3,period=6"
    t = np.array([0.0, 0.499, 0.5, 2.0, 3.499, 3.5, 6.0, 6.499, 6.5, 9.49, 9.5, 12.5])
    expected = [0.05, 0.05, 0.15, 0.15, 0.15, 0.05, 0.05, 0.05, 0.15, 0.15, 0.05, 0.15]
    np.testing.assert_allclose(ref(t), expected)
    assert ref.bounds() == pytest.approx((0.05, 0.15))
    assert ref.check_range(0.0, STROKE) is ref


def test_scalar_in_scalar_out_array_in_array_out() -> None:
    ref = parse_profile(DEFAULT_PROFILE_SPEC)
    assert isinstance(ref(1.0), float) and ref(1.0) == pytest.approx(0.15)
    out = ref(np.zeros((3, 4)))
    assert out.shape == (3, 4) and np.all(out == 0.05)


@pytest.mark.parametrize(
    "spec",
    [
        DEFAULT_PROFILE_SPEC,
        "square:amplitude=0.1,width=1",
        "step:amplitude=0.1,offset=0.05,start=0.5",
        "trapezoid:amplitude=0.1,offset=0.05,start=0.5,ramp=0.4,hold=1,period=4",
        "trapezoid:amplitude=-0.02,offset=0.1,ramp=0.1,hold=0",
        "sine:amplitude=0.02,offset=0.1,frequency=0.5",
        "sine:amplitude=0.02,offset=0.1,frequency=0.5,start=1.25",
        "const:0.05",
    ],
)
def test_canonical_spec_parses_back_to_an_equal_profile(spec: str) -> None:
    ref = parse_profile(spec)
    again = parse_profile(ref.spec)
    assert again == ref and hash(again) == hash(ref) and again.spec == ref.spec
    t = np.linspace(-1, 20, 2001)
    np.testing.assert_array_equal(again(t), ref(t))


finite = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)
duration = st.floats(min_value=1e-3, max_value=10.0, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(
    kind=st.sampled_from(["square", "step", "trapezoid", "sine", "const"]),
    a=finite,
    o=finite,
    start=st.floats(min_value=0.0, max_value=5.0, allow_nan=False),
    d1=duration,
    d2=duration,
    periodic=st.booleans(),
)
def test_any_valid_profile_round_trips(
    kind: str, a: float, o: float, start: float, d1: float, d2: float, periodic: bool
) -> None:
    if kind == "square":
        spec = f"square:amplitude={a!r},offset={o!r},start={start!r},width={d1!r}"
        spec += f",period={d1 + d2!r}" if periodic else ""
    elif kind == "step":
        spec = f"step:amplitude={a!r},offset={o!r},start={start!r}"
    elif kind == "trapezoid":
        spec = f"trapezoid:amplitude={a!r},offset={o!r},start={start!r},ramp={d1!r},hold={d2!r}"
        spec += f",period={2 * d1 + d2 + 1!r}" if periodic else ""
    elif kind == "sine":
        spec = f"sine:amplitude={a!r},offset={o!r},frequency={d1!r},start={start!r}"
    else:
        spec = f"const:{o!r}"
    ref = parse_profile(spec)
    assert parse_profile(ref.spec) == ref
    t = np.linspace(-1.0, 25.0, 2601)
    values = ref(t)
    lo, hi = ref.bounds()
    assert np.all(values >= lo - 1e-12) and np.all(values <= hi + 1e-12)


def test_single_square_pulse_without_period() -> None:
    ref = parse_profile("square:amplitude=0.1,offset=0.05,start=1,width=2")
    np.testing.assert_allclose(ref([0.5, 1.0, 2.9, 3.0, 100.0]), [0.05, 0.15, 0.15, 0.05, 0.05])
    assert "period" not in ref.spec


def test_step() -> None:
    ref = parse_profile("step:amplitude=0.1,offset=0.05,start=0.5")
    np.testing.assert_allclose(ref([0.0, 0.4999, 0.5, 1e4]), [0.05, 0.05, 0.15, 0.15])
    down = parse_profile("step:amplitude=-0.04,offset=0.1")
    assert down(0.0) == pytest.approx(0.06)
    assert down.bounds() == pytest.approx((0.06, 0.1))


def test_trapezoid() -> None:
    ref = parse_profile("trapezoid:amplitude=0.1,offset=0.05,start=0.5,ramp=0.4,hold=1,period=4")
    t = np.array([0.0, 0.5, 0.7, 0.9, 1.4, 1.9, 2.1, 2.3, 3.0, 4.5, 4.7, 8.9])
    expected = [0.05, 0.05, 0.10, 0.15, 0.15, 0.15, 0.10, 0.05, 0.05, 0.05, 0.10, 0.15]
    np.testing.assert_allclose(ref(t), expected, atol=1e-12)
    # Continuous: no jumps anywhere (steps of 1 ms move it by at most slope * 1 ms).
    dense = ref(np.arange(0, 12, 0.001))
    assert np.max(np.abs(np.diff(dense))) <= 0.1 / 0.4 * 0.001 + 1e-12
    once = parse_profile("trapezoid:amplitude=0.1,offset=0.05,ramp=0.4,hold=1")
    assert once(100.0) == pytest.approx(0.05) and once(1.0) == pytest.approx(0.15)


def test_sine() -> None:
    ref = parse_profile("sine:amplitude=0.02,offset=0.1,frequency=0.5,start=1")
    t = np.array([0.0, 1.0, 1.5, 2.0, 2.5, 3.0])
    np.testing.assert_allclose(ref(t), [0.1, 0.1, 0.12, 0.1, 0.08, 0.1], atol=1e-12)
    assert ref.bounds() == pytest.approx((0.08, 0.12))
    dense = ref(np.linspace(0, 10, 100_001))
    assert dense.min() == pytest.approx(0.08, abs=1e-9) and dense.max() == pytest.approx(0.12)


def test_const() -> None:
    ref = parse_profile("const:0.05")
    assert ref(123.0) == 0.05 and np.all(ref(np.arange(5.0)) == 0.05)
    assert parse_profile("const:value=0.05") == ref


def test_csv_interpolates_and_holds_the_ends(tmp_path: Path) -> None:
    path = tmp_path / "ref.csv"
    path.write_text("t_s,position_m\n# ramp up and hold\n1.0,0.05\n2.0,0.15\n4.0,0.10\n")
    ref = parse_profile(f"csv:{path}")
    assert isinstance(ref, CsvProfile) and ref.spec == f"csv:{path}"
    np.testing.assert_allclose(
        ref([0.0, 1.0, 1.5, 2.0, 3.0, 4.0, 50.0]), [0.05, 0.05, 0.10, 0.15, 0.125, 0.10, 0.10]
    )
    assert ref.bounds() == (0.05, 0.15)
    assert parse_profile(ref.spec) == ref
    headerless = tmp_path / "plain.csv"
    headerless.write_text("0,0.05\n1,0.06\n")
    assert parse_profile(f"csv:{headerless}")(0.5) == pytest.approx(0.055)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("", "holds no rows"),
        ("t_s,position_m\n", "holds no rows"),
        ("0,0.05\n1\n", "line 2: expected 2 column"),
        ("0,0.05\n1,abc\n", "line 2: not numbers"),
        ("0,0.05\n1,inf\n", "line 2: values must be finite"),
        ("0,0.05\n1,0.06\n1,0.07\n", "times must increase strictly.*t=1.0 follows t=1.0"),
    ],
)
def test_bad_csv_files(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(ConfigError, match=match):
        parse_profile(f"csv:{path}")


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("", "empty"),
        ("ramp:amplitude=0.1", "unknown profile 'ramp'"),
        ("square:amplitude=0.1", "missing parameter.*width"),
        ("square:amplitude=0.1,width=1,duty=0.5", "unknown parameter.*duty"),
        ("step:amplitude=big", "amplitude='big' is not a number"),
        ("square:amplitude=0.1,width=0", "width='0' must be greater than 0"),
        ("square:amplitude=0.1,width=4,period=3", "width=4 is longer than period=3"),
        ("square:amplitude=0.1,width=1,start=-1", "start='-1' must be at least 0"),
        ("trapezoid:amplitude=0.1,ramp=1,hold=2,period=3", "2\\*ramp \\+ hold = 4 s"),
        ("trapezoid:amplitude=0.1,ramp=0,hold=2", "ramp='0' must be greater than 0"),
        ("sine:amplitude=0.1,frequency=-1", "frequency='-1' must be greater than 0"),
        ("sine:amplitude=0.1,frequency=nan", "not finite"),
        ("step:amplitude=0.1,amplitude=0.2", "given twice"),
        ("step:0.1", "key=value parameters"),
        ("const:", "missing parameter.*value"),
        ("csv:", "needs a file"),
        ("csv:/nonexistent/ref.csv", "cannot read profile file '/nonexistent/ref.csv'"),
    ],
)
def test_bad_specs(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_profile(spec)


@pytest.mark.parametrize(
    ("spec", "ok"),
    [
        (DEFAULT_PROFILE_SPEC, True),
        ("square:amplitude=0.2,offset=0.05,width=1", False),  # 0.25 m: past the extended stop
        ("step:amplitude=-0.1,offset=0.05", False),  # -0.05 m: past the retracted stop
        ("sine:amplitude=0.1,offset=0.1,frequency=1", True),  # exactly 0 .. 0.2 m
        ("sine:amplitude=0.11,offset=0.1,frequency=1", False),
        ("trapezoid:amplitude=0.15,offset=0.05,ramp=0.1,hold=1", True),
        ("const:0.21", False),
    ],
)
def test_check_range(spec: str, ok: bool) -> None:
    ref = parse_profile(spec)
    if ok:
        assert ref.check_range(0.0, STROKE) is ref
    else:
        with pytest.raises(ConfigError, match=r"leaves the allowed range \[0, 0.2\] m"):
            ref.check_range(0.0, STROKE)
    # bounds() really are the extremes the profile reaches.
    values = ref(np.linspace(-1, 30, 310_001))
    lo, hi = ref.bounds()
    assert values.min() >= lo - 1e-12 and values.max() <= hi + 1e-12
    assert math.isclose(values.min(), lo, abs_tol=1e-6) and math.isclose(
        values.max(), hi, abs_tol=1e-6
    )


def test_check_range_of_a_csv_profile(tmp_path: Path) -> None:
    path = tmp_path / "ref.csv"
    path.write_text("0,0.05\n1,0.25\n")
    with pytest.raises(ConfigError, match=r"spans \[0.05, 0.25\] m"):
        parse_profile(f"csv:{path}").check_range(0.0, STROKE)
