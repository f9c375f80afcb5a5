"""Rows formatted in one compiled pass give the bytes of the printf formats, value by
value: the files' contract (``%.12g``, docs/files.md) does not change with the speed-up."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bbw.sessions.io.json_rows import FLOAT_FORMAT, encode_json_block, encode_json_rows


def _texts(values: np.ndarray) -> list[str]:
    """The field texts of a one-column JSON encoding of ``values``."""
    return [row.decode()[len('{"v":'):-1] for row in encode_json_rows({"v": values})]


def _adversarial_floats() -> np.ndarray:
    rng = np.random.default_rng(12)
    n = 20_000
    # 13-digit decimals ending in 5: the nearest doubles sit a hair above or below the
    # tie at the 12th digit, where the scaled product's error could flip the rounding
    ties = [float(f"{m}5e{x}") for m, x in zip(rng.integers(10**11, 10**12, n).tolist(),
                                                   rng.integers(-22, 8, n).tolist(), strict=True)]
    near_powers = [s * 10.0**x * f for x in range(-12, 18) for s in (1, -1)
                   for f in (1.0, 1 - 1e-13, 1 + 1e-13, 1 - 4e-13, 0.9999999999995)]
    special = [0.0, -0.0, np.nan, np.inf, -np.inf, 5e-324, 2.2250738585072014e-308, 1e-281,
               1e281, 1.7976931348623157e308, 999999999999.5, 99999999999.95, 1e-5, 1e-4,
               0.5, 123456789012.0, 1234567890123.0, 1e16, -1e100, 1e-100]
    ties = np.array(ties)
    return np.concatenate([
        rng.standard_normal(n) * 10.0 ** rng.integers(-15, 20, n),
        # the neighbours of the doubles nearest a tie: a product error of one ulp flips them
        np.nextafter(ties, np.inf), np.nextafter(ties, -np.inf),
        rng.integers(0, 2**63, n, dtype=np.int64).view(np.float64),  # any bit pattern
        np.round(rng.uniform(-300, 300, n), 4),
        ties, np.array(near_powers + special),
    ])


def test_floats_are_the_bytes_of_printf() -> None:
    values = _adversarial_floats()
    expected = [FLOAT_FORMAT % v if np.isfinite(v) else "null" for v in values.tolist()]
    assert _texts(values) == expected


def test_repeated_floats_copy_the_text_of_the_row_before() -> None:
    # runs of equal values (held estimates, a constant map) take the row before's text,
    # which is the printf text whether it was formatted in the pass or by Python;
    # 0.0 and -0.0 compare equal but are not the same text
    values = np.repeat(_adversarial_floats()[::7], 3)
    values[1::3] = np.where(values[1::3] == 0, -values[1::3], values[1::3])
    rows = encode_json_rows({"v": values, "w": values[::-1].copy()})
    expected = [FLOAT_FORMAT % v if np.isfinite(v) else "null" for v in values.tolist()]
    assert [row.decode().split(',"w":')[0][len('{"v":'):] for row in rows] == expected
    assert [row.decode()[:-1].split(',"w":')[1] for row in rows] == expected[::-1]


def test_ints_are_the_bytes_of_printf() -> None:
    info = np.iinfo(np.int64)
    values = np.array([0, -1, 9, 10, -10, 99, 100, info.max, info.min + 1, info.min,
                       *np.random.default_rng(3).integers(info.min, info.max, 5000)])
    assert _texts(values) == [str(v) for v in values.tolist()]


def test_rows_leave_the_gap_before_each_row() -> None:
    data, ends = encode_json_block({"n": np.array([1, -20, 300])}, gap=3)
    assert ends.tolist() == [10, 22, 34] and len(data) == 34
    starts = [0, *ends[:-1].tolist()]
    assert [bytes(data[a + 3:b]) for a, b in zip(starts, ends.tolist(), strict=True)] == [
        b'{"n":1}', b'{"n":-20}', b'{"n":300}']
    with pytest.raises(ValueError, match="different lengths"):
        encode_json_block({"a": np.zeros(2), "b": np.zeros(3)})


def test_json_rows_parse_to_the_columns_at_12_digits() -> None:
    rng = np.random.default_rng(5)
    columns = {
        "t_s": np.arange(1000) / 200.0,
        "p_bar": np.where(rng.random(1000) < 0.1, np.nan, rng.normal(40, 30, 1000)),
        "event": rng.integers(-1, 5, 1000),
        "zone": np.array(["dead", "contact", "pressure"])[rng.integers(0, 3, 1000) // 2 * 2],
        "ok": rng.random(1000) < 0.5,
        'quote"key': np.full(1000, 'a "b"', dtype=object),
    }
    block, ends = encode_json_block(columns)
    data = block.tobytes()
    rows = encode_json_rows(columns)
    assert b"".join(rows) == data and len(rows) == 1000 and ends[-1] == len(data)
    for k, row in enumerate(rows):
        parsed = json.loads(row)
        assert list(parsed) == list(columns)
        p = columns["p_bar"][k]
        expected_p = None if np.isnan(p) else float(FLOAT_FORMAT % p)
        assert parsed["p_bar"] == expected_p
        assert parsed["t_s"] == float(FLOAT_FORMAT % columns["t_s"][k])
        assert parsed["event"] == columns["event"][k] and parsed["ok"] == columns["ok"][k]
        assert parsed["zone"] == columns["zone"][k] and parsed['quote"key'] == 'a "b"'
