"""The parameter protocol's store: typed, bounded parameters with change hooks.

PX4 sends integer parameters "bytewise" (the int32's bits in the float field,
MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE); ArduPilot "C-cast" (the value
converted to float, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST).
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, IntEnum

log = logging.getLogger(__name__)

PARAM_ID_LEN = 16


class ParamType(IntEnum):
    """MAV_PARAM_TYPE values used here."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9

    @property
    def is_int(self) -> bool:
        return self is not ParamType.REAL32


class ParamEncoding(Enum):
    BYTEWISE = "bytewise"  # PX4
    C_CAST = "c_cast"  # ArduPilot


@dataclass(frozen=True, slots=True)
class ParamDef:
    name: str
    ptype: ParamType
    default: float
    min: float
    max: float
    unit: str = ""
    description: str = ""
    readonly: bool = False  # PARAM_SET is answered with the unchanged value

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= PARAM_ID_LEN:
            raise ValueError(f"parameter name {self.name!r} must be 1..16 characters")
        if not self.min <= self.default <= self.max:
            raise ValueError(f"parameter {self.name}: default {self.default} outside [{self.min}, {self.max}]")


class ParamSetError(ValueError):
    """A PARAM_SET that was refused; the message says why."""


ChangeHook = Callable[[str, float], None]


class ParamStore:
    def __init__(self, defs: list[ParamDef], encoding: ParamEncoding) -> None:
        self.encoding = encoding
        self._defs = {d.name: d for d in defs}
        if len(self._defs) != len(defs):
            raise ValueError("duplicate parameter names")
        self._names = [d.name for d in defs]
        self._index = {n: i for i, n in enumerate(self._names)}
        self._values: dict[str, float] = {d.name: (float(int(d.default)) if d.ptype.is_int else float(d.default))
                                          for d in defs}
        self._hooks: list[ChangeHook] = []

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: str) -> bool:
        return name in self._defs

    @property
    def names(self) -> list[str]:
        return list(self._names)

    def definition(self, name: str) -> ParamDef:
        return self._defs[name]

    def index_of(self, name: str) -> int:
        return self._index[name]

    def name_at(self, index: int) -> str | None:
        return self._names[index] if 0 <= index < len(self._names) else None

    def get(self, name: str) -> float:
        return self._values[name]

    def get_int(self, name: str) -> int:
        return int(self._values[name])

    def add_hook(self, hook: ChangeHook) -> None:
        self._hooks.append(hook)

    # ------------------------------------------------------------- wire format
    def wire_value(self, name: str) -> float:
        """The PARAM_VALUE float field for this parameter."""
        d = self._defs[name]
        v = self._values[name]
        if d.ptype.is_int and self.encoding is ParamEncoding.BYTEWISE:
            return _int_bits_as_float(int(v), d.ptype)
        return float(v)

    def from_wire(self, name: str, wire_value: float, wire_type: int) -> float:
        """Decode a PARAM_SET's value for ``name``; ParamSetError if it cannot be."""
        d = self._defs[name]
        if self.encoding is ParamEncoding.BYTEWISE:
            try:
                wtype = ParamType(wire_type)
            except ValueError:
                raise ParamSetError(f"unknown param_type {wire_type}") from None
            if wtype.is_int != d.ptype.is_int:
                raise ParamSetError(f"type mismatch: sent {wtype.name}, is {d.ptype.name}")
            if d.ptype.is_int:
                return float(_float_bits_as_int(wire_value, wtype))
            return float(wire_value)
        # C-cast: the float is the value, whatever the declared type
        return float(wire_value)

    # ------------------------------------------------------------------ setting
    def set(self, name: str, value: float) -> float:
        """Validate and store ``value`` (internal or decoded wire value); returns the stored value."""
        d = self._defs[name]
        if d.readonly:
            raise ParamSetError("read-only")
        if not math.isfinite(value):
            raise ParamSetError("not finite")
        if d.ptype.is_int:
            if value != math.floor(value):
                raise ParamSetError("not an integer")
            value = float(int(value))
        else:
            value = float(struct.unpack("<f", struct.pack("<f", value))[0])  # what fits in the float field
        if not d.min <= value <= d.max:
            raise ParamSetError(f"outside [{d.min:g}, {d.max:g}]")
        old = self._values[name]
        self._values[name] = value
        if value != old:
            log.info("param %s: %g -> %g", name, old, value)
            for h in self._hooks:
                h(name, value)
        return value

    def force(self, name: str, value: float) -> None:
        """Set a read-only parameter from the simulator's side (no hooks, no checks)."""
        self._values[name] = float(value)


def _int_bits_as_float(v: int, ptype: ParamType) -> float:
    if ptype in (ParamType.UINT8, ParamType.UINT16, ParamType.UINT32):
        raw = struct.pack("<I", v & 0xFFFFFFFF)
    else:
        raw = struct.pack("<i", v)
    return float(struct.unpack("<f", raw)[0])


def _float_bits_as_int(f: float, ptype: ParamType) -> int:
    raw = struct.pack("<f", f)
    if ptype is ParamType.UINT8:
        return raw[0]
    if ptype is ParamType.INT8:
        return struct.unpack("<b", raw[:1])[0]
    if ptype is ParamType.UINT16:
        return int(struct.unpack("<H", raw[:2])[0])
    if ptype is ParamType.INT16:
        return int(struct.unpack("<h", raw[:2])[0])
    if ptype is ParamType.UINT32:
        return int(struct.unpack("<I", raw)[0])
    return int(struct.unpack("<i", raw)[0])
