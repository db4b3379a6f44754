"""Log replay: PX4 .ulg, ArduPilot DataFlash .bin and MAVLink .tlog through the one Pipeline.

Readers (``ulog``, ``dataflash``, ``tlog``) turn a log into typed samples on the
log's vehicle clock; ``driver`` calibrates the thrust scale from the log's own
hover/landed windows and runs :class:`companion.core.pipeline.Pipeline`;
``outputs`` writes events.jsonl, wrench.csv and summary.json; ``cli`` is
``companion replay``. Usage and semantics: docs/REPLAY.md.
"""
