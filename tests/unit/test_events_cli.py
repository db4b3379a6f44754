"""``companion events``: a journal as a table (newest last), a torn last line skipped, rotated
files included, ``--jsonl`` writing the plain events; a directory resolves to its events.jsonl."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli import main
from companion.io.journal import Journal

RECS = [
    {"v": 1, "type": "link", "t_s": 0.0, "what": "link_up", "detail": "udpin:127.0.0.1:14540"},
    {"v": 1, "type": "collision", "t_s": 3.25, "force_ned": [12.5, 0.1, -0.2], "surface_class": "rigid",
     "contact_point_b": [0.27, 0.0, 0.0], "confidence": 0.93, "settings": {"f_c_n": [4, 4, 4]}},
    {"v": 1, "type": "reflex_end", "t_s": 5.6, "reaction": "bounce", "reason": "settled", "pos_ned": [0.2, 0, -1]},
]


def journal(tmp_path: Path, rotate: bool = False) -> Path:
    p = tmp_path / "events.jsonl"
    j = Journal(p, rotate_bytes=1024)
    if rotate:  # push the first records into events.jsonl.1
        for i in range(12):
            j.append({"v": 1, "type": "fault", "t_s": i * 0.1, "fault": "stream_rate_low", "detail": "x" * 60})
    for r in RECS:
        j.append(r)
    j.close()
    with p.open("ab") as f:
        f.write(b'{"v":1,"type":"coll')  # power lost mid-write
    return p


def test_table_newest_last_and_plain_jsonl(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = journal(tmp_path)
    out = tmp_path / "plain" / "events.jsonl"
    assert main(["events", str(tmp_path), "--jsonl", str(out)]) == 0
    text = capsys.readouterr().out
    assert "3 events" in text
    i_link, i_coll, i_end = (text.index(s) for s in ("link_up", "surface_class=rigid", "reaction=bounce"))
    assert i_link < i_coll < i_end
    plain = [json.loads(x) for x in out.read_text().splitlines()]
    assert plain == RECS  # no seq, nothing else changed
    assert p.exists()


def test_rotated_files_are_read_oldest_first(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = journal(tmp_path, rotate=True)
    assert (tmp_path / "events.jsonl.1").exists()
    out = tmp_path / "all.jsonl"
    assert main(["events", str(p), "--jsonl", str(out)]) == 0
    recs = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(recs) == 15 and recs[-3:] == RECS
    assert "15 events" in capsys.readouterr().out


def test_missing_journal_is_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["events", str(tmp_path / "nope.jsonl")]) == 2
    assert "no such journal" in capsys.readouterr().err


def test_follow_prints_records_as_they_are_appended(tmp_path: Path) -> None:
    import os
    import select
    import subprocess
    import sys
    import time

    p = journal(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "companion.cli", "events", str(p), "--follow"],
                            stdout=subprocess.PIPE, text=True, env=dict(os.environ, COLUMNS="200"))
    try:
        assert proc.stdout is not None
        # GIVEN the table of what is there
        seen = ""
        while "└" not in seen:  # the table's last line
            line = proc.stdout.readline()
            assert line, "companion events exited"
            seen += line
        # WHEN the daemon appends a record (the torn line before it is repaired by the journal)
        j = Journal(p)
        j.append({"v": 1, "type": "landing", "t_s": 9.5, "consistent": True, "tilt_deg": 1.0})
        j.close()
        # THEN it is printed with its seq, within a few polls
        deadline = time.monotonic() + 10.0
        line = ""
        while "landing" not in line:
            left = deadline - time.monotonic()
            # select: a missing line fails the test in 10 s instead of blocking readline forever
            assert left > 0 and select.select([proc.stdout], [], [], left)[0], "the appended record was not printed"
            line = proc.stdout.readline()
        assert line.split()[0] == "4" and "consistent=True" in line
    finally:
        proc.kill()
        proc.wait(timeout=5)
