"""``bench/bench_tags.py``, the per-packet cost of the tags: it times the wire paths the nodes run, checks that every
verified packet decodes to the message signed, and its ``extra`` figures are the tagged path minus the untagged
one."""

from __future__ import annotations

import sys

import pytest
from ros_helpers import ROOT

sys.path.insert(0, str(ROOT / "bench"))
import bench_tags


def test_every_kind_is_timed_and_the_extras_are_the_differences():
    figures = bench_tags.measure(40)
    assert set(figures) == {"setpoint", "multipliers"}
    for row in figures.values():
        assert all(row[k] > 0 for k in ("plain_encode_us", "signed_encode_us", "plain_decode_us", "verified_decode_us"))
        assert row["sign_extra_us"] == pytest.approx(row["signed_encode_us"] - row["plain_encode_us"], abs=0.011)
        assert row["verify_extra_us"] == pytest.approx(row["verified_decode_us"] - row["plain_decode_us"], abs=0.011)


def test_a_packet_that_does_not_verify_to_the_message_signed_stops_the_benchmark(monkeypatch):
    """The check is real: a signer that tags other data than it was given makes the run fail, not report."""
    sign = bench_tags.Authenticator.sign

    def altered(self, topic, dims, data, receivers):
        data = data.copy()
        data[-1] += 1.0
        return sign(self, topic, dims, data, receivers)

    monkeypatch.setattr(bench_tags.Authenticator, "sign", altered)
    with pytest.raises(AssertionError, match="does not decode to the message signed"):
        bench_tags.measure(5)
