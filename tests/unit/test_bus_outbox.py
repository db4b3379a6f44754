"""The bus's outbox policy without a network: events come out in seq order, each once; beyond the
outbox's capacity they are re-read from the journal; without a journal they are counted as lost,
never silently skipped. The wrench encodings round-trip."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from companion.config.service import WrenchEncoding
from companion.io.bus import BusStats, Outbox, decode_wrench, encode_wrench
from companion.io.journal import Journal


def drain(ob: Outbox) -> list[int]:
    out = []
    while (rec := ob.peek()) is not None:
        out.append(int(rec["seq"]))
        ob.done(rec)
    return out


def test_overflow_is_read_back_from_the_journal_in_order(tmp_path: Path) -> None:
    # GIVEN a journal that already holds 3 records from an earlier run
    j = Journal(tmp_path / "events.jsonl")
    for i in range(3):
        j.append({"v": 1, "type": "fault", "t_s": float(i)})
    stats = BusStats()
    ob = Outbox(16, j.path, j.seq, stats)
    # WHEN 50 events are journaled and offered while nobody listens (capacity 16)
    for i in range(50):
        d = {"v": 1, "type": "link", "t_s": float(i)}
        d["seq"] = j.append(d)
        ob.offer(d)
    assert ob.pending == 50 and stats.events_spilled == 34
    # THEN they come out 4..53, the earlier run's records not again, 34 of them from disk
    assert drain(ob) == list(range(4, 54))
    assert stats.events_from_journal == 34 and stats.events_published == 50 and stats.events_lost == 0
    # and live ones continue from there
    d = {"v": 1, "type": "link", "t_s": 99.0}
    d["seq"] = j.append(d)
    ob.offer(d)
    assert drain(ob) == [54] and ob.pending == 0
    j.close()


def test_without_a_journal_the_bus_numbers_and_counts_losses() -> None:
    stats = BusStats()
    ob = Outbox(16, None, 0, stats)
    for i in range(20):
        ob.offer({"v": 1, "type": "link", "t_s": float(i)})
    assert drain(ob) == list(range(1, 17))
    assert stats.events_lost == 4 and ob.pending == 0


@pytest.mark.parametrize("enc", list(WrenchEncoding))
def test_wrench_encodings_round_trip(enc: WrenchEncoding) -> None:
    raw = encode_wrench(12.345678, (1.5, -2.25, 3.0), (0.01, -0.02, 0.03), enc)
    d = decode_wrench(raw)
    assert d["v"] == 1 and math.isclose(d["t_s"], 12.345678, abs_tol=1e-6)
    assert d["force_ned"] == pytest.approx([1.5, -2.25, 3.0], abs=1e-4)
    assert d["torque_ned"] == pytest.approx([0.01, -0.02, 0.03], abs=1e-5)
    assert len(raw) == (33 if enc is WrenchEncoding.COMPACT else len(raw))
    with pytest.raises(ValueError):
        decode_wrench(raw[:-1] if enc is WrenchEncoding.COMPACT else b"\x02" * 33)


def test_non_finite_wrench_is_null_in_json() -> None:
    d = decode_wrench(encode_wrench(1.0, (math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), WrenchEncoding.JSON))
    assert d["force_ned"][0] is None and d["torque_ned"][1] is None
