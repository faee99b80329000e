"""Binary sample layouts of the rig link (``setpoint.schema.json``, ``measurement.schema.json``).

The layouts are read from the ``x-binary`` block of the two JSON Schema files (the
language-neutral contract), so this codec and rig software in another language implement
the same thing: header fields then arrays, packed, little-endian, array lengths from
header counts.

:func:`encode_setpoint` / :func:`decode_setpoint` and :func:`encode_measurement` /
:func:`decode_measurement` are the fast paths (struct and numpy, a few microseconds);
a message may hold several records back to back (``b"".join`` of encoded records), which
:func:`decode_setpoints` / :func:`decode_measurements` split;
:func:`to_document` gives the decoded JSON form the schemas validate.
"""

from __future__ import annotations

import functools
import json
import struct
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

import numpy as np

from .errors import FlexinvError

_TYPES = {"uint16": "H", "int16": "h", "uint32": "I", "int32": "i", "uint64": "Q",
          "int64": "q", "float64": "d", "float32": "f"}

#: setpoint flags
SP_LAST, SP_HOLD = 1, 2
#: measurement flags
MS_UNDERRUN, MS_LAST, MS_MISSED = 1, 2, 4
#: measurement states (FAULT: the rig stopped on an internal failure, e.g. a diverged
#: simulation; it must be reset)
STATE_READY, STATE_RUNNING, STATE_HOLD, STATE_DONE, STATE_FAULT = 0, 1, 2, 3, 4
STATE_NAMES = ("ready", "running", "hold", "done", "fault")


@dataclass(frozen=True)
class Layout:
    """A binary layout: header struct, array names and their count fields."""

    name: str
    header_names: tuple[str, ...]
    header: struct.Struct
    arrays: tuple[tuple[str, str], ...]  # (array name, count field)
    version: int

    def size(self, counts: dict[str, int]) -> int:
        return self.header.size + 8 * sum(counts[c] for _, c in self.arrays)


@functools.lru_cache(maxsize=4)
def layout(name: str) -> Layout:
    """The layout of ``"setpoint"`` or ``"measurement"`` from its schema file."""
    text = resources.files("flexinv.schemas").joinpath(f"{name}.schema.json").read_text(
        encoding="utf-8")
    spec = json.loads(text)["x-binary"]
    if spec["byte_order"] != "little":
        raise ValueError(f"{name}: only little-endian layouts are supported")
    fmt = "<" + "".join(_TYPES[f["type"]] for f in spec["header"])
    arrays = tuple((a["name"], a["count"]) for a in spec["arrays"])
    for a in spec["arrays"]:
        if a["type"] != "float64":
            raise ValueError(f"{name}.{a['name']}: arrays are float64")
    return Layout(name, tuple(f["name"] for f in spec["header"]), struct.Struct(fmt), arrays,
                  int(spec["header"][0]["const"]))


# ------------------------------------------------------------------------------ setpoint
@dataclass(frozen=True)
class SetpointSample:
    """A decoded setpoint: ``position``, ``velocity``, ``current`` of shape (n_a,)."""

    k: int
    flags: int
    t_send_ns: int
    position: np.ndarray
    velocity: np.ndarray
    current: np.ndarray


def encode_setpoint(k: int, position, velocity, current, flags: int = 0,
                    t_send_ns: int = 0) -> bytes:
    """The binary setpoint (``setpoint.schema.json``)."""
    lay = layout("setpoint")
    pos = np.asarray(position, dtype="<f8")
    n_a = pos.size
    body = np.concatenate([pos, np.asarray(velocity, dtype="<f8"),
                           np.asarray(current, dtype="<f8")])
    if body.size != 3 * n_a:
        raise FlexinvError("invalid_task", "setpoint arrays must all have n_a entries")
    return lay.header.pack(lay.version, n_a, flags, k, t_send_ns) + body.tobytes()


def _setpoint_at(data: bytes, off: int) -> tuple[SetpointSample, int]:
    lay = layout("setpoint")
    hs = lay.header.size
    left = len(data) - off
    if left < hs:
        raise FlexinvError("invalid_task", f"setpoint record at byte {off}: {left} bytes are "
                           f"shorter than its {hs}-byte header")
    version, n_a, flags, k, t_send = lay.header.unpack_from(data, off)
    size = hs + 24 * n_a
    if version != lay.version or n_a == 0 or left < size:
        raise FlexinvError("invalid_task", f"setpoint record at byte {off}: version {version}, "
                           f"n_a {n_a}, {left} bytes left (expected version {lay.version}, "
                           f"{size} bytes)")
    body = np.frombuffer(data, dtype="<f8", count=3 * n_a, offset=off + hs)
    return (SetpointSample(k, flags, t_send, body[:n_a], body[n_a:2 * n_a], body[2 * n_a:]),
            off + size)


def _one_record(parse_at, data: bytes, what: str):
    record, end = parse_at(data, 0)
    if end != len(data):
        raise FlexinvError("invalid_task", f"{what} message of {len(data)} bytes holds more "
                           f"than one {end}-byte record (use decode_{what}s)")
    return record


def _records(parse_at, data: bytes) -> list:
    out, off = [], 0
    while off < len(data) or not out:
        record, off = parse_at(data, off)
        out.append(record)
    return out


def decode_setpoint(data: bytes) -> SetpointSample:
    """Parse a message of exactly one binary setpoint; a malformed message raises
    ``FlexinvError('invalid_task')``."""
    return _one_record(_setpoint_at, data, "setpoint")


def decode_setpoints(data: bytes) -> list[SetpointSample]:
    """Parse a message of one or more setpoint records back to back, in order."""
    return _records(_setpoint_at, data)


@functools.lru_cache(maxsize=8)
def _setpoint_rows_dtype(n_a: int) -> np.dtype:
    lay = layout("setpoint")
    head = [(name, "<" + code) for name, code in zip(lay.header_names,
                                                      lay.header.format.lstrip("<"),
                                                      strict=True)]
    return np.dtype(head + [("body", "<f8", (3 * n_a,))])


def decode_setpoint_rows(data: bytes) -> tuple[list[int], list[int], list[int], np.ndarray]:
    """Every record of a setpoint message at once (one numpy view instead of an object per
    record): the indices ``k``, ``flags`` and ``t_send_ns`` (lists) and the rows
    [position | velocity | current], shape (N, 3 n_a). A message whose records differ in
    their actuator count is decoded record by record; a malformed one raises
    ``FlexinvError('invalid_task')`` as :func:`decode_setpoints` does."""
    lay = layout("setpoint")
    hs = lay.header.size
    if len(data) >= hs:
        version, n_a = lay.header.unpack_from(data, 0)[:2]
        dt = _setpoint_rows_dtype(n_a) if n_a else None
        if dt is not None and version == lay.version and len(data) % dt.itemsize == 0:
            rec = np.frombuffer(data, dtype=dt)
            if (rec["version"] == lay.version).all() and (rec["n_a"] == n_a).all():
                return (rec["k"].tolist(), rec["flags"].tolist(), rec["t_send_ns"].tolist(),
                        rec["body"])
    sps = decode_setpoints(data)
    if len({sp.position.size for sp in sps}) != 1:
        raise FlexinvError("invalid_task", "setpoint message: records of different "
                           "actuator counts")
    return ([sp.k for sp in sps], [sp.flags for sp in sps], [sp.t_send_ns for sp in sps],
            np.array([np.concatenate([sp.position, sp.velocity, sp.current]) for sp in sps]))


# --------------------------------------------------------------------------- measurement
def _empty() -> np.ndarray:
    return np.zeros(0)


@dataclass(frozen=True)
class Measurement:
    """What the rig measures at its sample k (t = t_k): the one record of a measurement from
    the plant to the controllers and the run report, and exactly what the binary layout
    (``measurement.schema.json``) carries.

    Attributes
    ----------
    k : int
        Rig sample index.
    t : float
        Rig time t_k [s].
    encoders : ndarray, shape (f_a,)
        Actuator positions [m] (quantised).
    curvatures : ndarray, shape (n_g,)
        Strain-gauge curvatures [1/m].
    currents : ndarray, shape (f_a,)
        Measured motor currents [A].
    r_true : ndarray, shape (f_o,)
        Exact end-effector position [m] (simulator only, for validation: controllers must
        not use it).
    q_true : ndarray, shape (f,)
        True chain coordinates (simulator only).
    voltage : ndarray, shape (f_a,)
        Motor voltages applied over the sample that led here [V].
    state : int
        The rig's state (``STATE_*``).
    flags : int
        ``MS_*`` bits.
    setpoint_k : int
        Index of the setpoint applied over the sample that led here, -1 if none.
    t_pub_ns, t_echo_ns : int
        Publication time of the record and the ``t_send_ns`` of that setpoint [ns].
    underruns, missed : int
        The rig's counters of the run so far.
    """

    k: int
    t: float
    encoders: np.ndarray
    curvatures: np.ndarray
    currents: np.ndarray
    r_true: np.ndarray
    q_true: np.ndarray = field(default_factory=_empty)
    voltage: np.ndarray = field(default_factory=_empty)
    state: int = STATE_READY
    flags: int = 0
    setpoint_k: int = -1
    t_pub_ns: int = 0
    t_echo_ns: int = 0
    underruns: int = 0
    missed: int = 0


def encode_measurement(m: Measurement, t_pub_ns: int | None = None) -> bytes:
    """The binary measurement (``measurement.schema.json``) of ``m``; ``t_pub_ns``, when
    given, replaces its publication time (cheaper than a copy of ``m``)."""
    lay = layout("measurement")
    arrs = [np.asarray(a, dtype="<f8").ravel() for a in
            (m.encoders, m.curvatures, m.currents, m.r_true, m.q_true, m.voltage)]
    n_a, n_g, n_r, n_q = arrs[0].size, arrs[1].size, arrs[3].size, arrs[4].size
    if arrs[2].size != n_a or arrs[5].size != n_a:
        raise FlexinvError("invalid_task", "measurement: currents and voltage need n_a entries")
    head = lay.header.pack(lay.version, n_a, n_g, n_r, n_q, m.state, m.flags, m.k,
                           m.setpoint_k, m.t, m.t_pub_ns if t_pub_ns is None else t_pub_ns,
                           m.t_echo_ns, m.underruns, m.missed)
    return head + np.concatenate(arrs).tobytes()


def _measurement_at(data: bytes, off: int) -> tuple[Measurement, int]:
    lay = layout("measurement")
    hs = lay.header.size
    left = len(data) - off
    if left < hs:
        raise FlexinvError("invalid_task", f"measurement record at byte {off}: {left} bytes "
                           f"are shorter than its {hs}-byte header")
    (version, n_a, n_g, n_r, n_q, state, flags, k, spk, t, t_pub, t_echo, under,
     missed) = lay.header.unpack_from(data, off)
    n = 3 * n_a + n_g + n_r + n_q
    if version != lay.version or left < hs + 8 * n:
        raise FlexinvError("invalid_task", f"measurement record at byte {off}: version "
                           f"{version}, {left} bytes left (expected version {lay.version}, "
                           f"{hs + 8 * n} bytes)")
    b = np.frombuffer(data, dtype="<f8", count=n, offset=off + hs)
    i1, i2, i3 = n_a, n_a + n_g, 2 * n_a + n_g
    i4, i5 = i3 + n_r, i3 + n_r + n_q
    return (Measurement(k, t, b[:i1], b[i1:i2], b[i2:i3], b[i3:i4], b[i4:i5], b[i5:], state,
                        flags, spk, t_pub, t_echo, under, missed), off + hs + 8 * n)


def decode_measurement(data: bytes) -> Measurement:
    """Parse a message of exactly one binary measurement; malformed input raises
    ``FlexinvError('invalid_task')``."""
    return _one_record(_measurement_at, data, "measurement")


def decode_measurements(data: bytes) -> list[Measurement]:
    """Parse a message of one or more measurement records back to back, in order."""
    return _records(_measurement_at, data)


# ------------------------------------------------------------------------------ JSON form
def to_document(sample: SetpointSample | Measurement) -> dict[str, Any]:
    """The decoded JSON form of a sample (validated by the schema of its kind)."""
    def arr(a: np.ndarray) -> list:
        return [float(x) if np.isfinite(x) else None for x in a]

    if isinstance(sample, SetpointSample):
        return {"version": 1, "n_a": int(sample.position.size), "flags": sample.flags,
                "k": sample.k, "t_send_ns": sample.t_send_ns,
                "position": arr(sample.position), "velocity": arr(sample.velocity),
                "current": arr(sample.current)}
    s = sample
    return {"version": 1, "n_a": int(s.encoders.size), "n_g": int(s.curvatures.size),
            "n_r": int(s.r_true.size), "n_q": int(s.q_true.size), "state": s.state,
            "flags": s.flags, "k": s.k, "setpoint_k": s.setpoint_k, "t": s.t,
            "t_pub_ns": s.t_pub_ns, "t_echo_ns": s.t_echo_ns, "underruns": s.underruns,
            "missed": s.missed, "encoders": arr(s.encoders), "curvatures": arr(s.curvatures),
            "currents": arr(s.currents), "r_true": arr(s.r_true), "q_true": arr(s.q_true),
            "voltage": arr(s.voltage)}


def schema(name: str) -> dict[str, Any]:
    """The JSON Schema of ``"setpoint"`` or ``"measurement"``."""
    return json.loads(resources.files("flexinv.schemas").joinpath(
        f"{name}.schema.json").read_text(encoding="utf-8"))
