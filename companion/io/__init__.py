"""The daemon's MAVLink I/O: the one decoder (live link and log replay) and the outgoing encoders.

``decode``: pymavlink messages -> ``companion.core.samples`` on the vehicle's clock.
``encode``: ``SetpointCommand`` -> SET_ATTITUDE_TARGET behind a safety check, and the
commands the daemon sends (PARAM_SET, DO_SET_MODE, SET_MESSAGE_INTERVAL).
Imports ``companion.core`` and ``companion.link`` only, never ``sim``.
"""
