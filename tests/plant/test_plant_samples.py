"""The binary sample layouts of schemas/: round trip, schema validation, rejection."""

from __future__ import annotations

import numpy as np
import pytest
from jsonschema import Draft202012Validator

from flexinv.schemas import samples as S
from flexinv.schemas.errors import FlexinvError


def test_setpoint_round_trip_and_schema():
    data = S.encode_setpoint(7, [0.1, 0.2], [1.0, -1.0], [0.5, -0.25], S.SP_LAST, 123)
    assert len(data) == 24 + 24 * 2
    sp = S.decode_setpoint(data)
    assert sp.k == 7 and sp.flags == S.SP_LAST and sp.t_send_ns == 123
    np.testing.assert_array_equal(sp.velocity, [1.0, -1.0])
    Draft202012Validator(S.schema("setpoint")).validate(S.to_document(sp))


def test_measurement_round_trip_and_schema():
    kw = dict(state=S.STATE_RUNNING, flags=S.MS_UNDERRUN, k=11, setpoint_k=3, t=0.0055,
              t_pub_ns=5, t_echo_ns=4, underruns=1, missed=0, encoders=[1.0, 2.0],
              curvatures=[0.01, 0.02], currents=[0.1, 0.2], r_true=[0.0, -0.55],
              q_true=np.arange(5.0), voltage=[3.0, 4.0])
    data = S.encode_measurement(S.Measurement(**kw))
    assert len(data) == 64 + 8 * (3 * 2 + 2 + 2 + 5)
    m = S.decode_measurement(data)
    assert (m.k, m.setpoint_k, m.state, m.flags, m.underruns) == (11, 3, 1, 1, 1)
    np.testing.assert_array_equal(m.q_true, np.arange(5.0))
    np.testing.assert_array_equal(m.voltage, [3.0, 4.0])
    Draft202012Validator(S.schema("measurement")).validate(S.to_document(m))


def test_layout_sizes_follow_the_schema_files():
    assert S.layout("setpoint").header.size == 24
    assert S.layout("measurement").header.size == 64


@pytest.mark.parametrize("data", [b"", b"\x01\x00", bytes(30)])
def test_malformed_samples_are_rejected(data):
    with pytest.raises(FlexinvError):
        S.decode_setpoint(data)
    with pytest.raises(FlexinvError):
        S.decode_measurement(data)


def _measurement(k: int) -> bytes:
    return S.encode_measurement(S.Measurement(
        state=S.STATE_RUNNING, flags=0, k=k, setpoint_k=k - 1, t=k * 5e-4, t_pub_ns=k,
        t_echo_ns=0, underruns=0, missed=0, encoders=[k, -k], curvatures=[0.0, 0.0],
        currents=[0.0, 0.0], r_true=[0.0, -0.55], q_true=np.full(5, float(k)),
        voltage=[0.0, 0.0]))


def test_batched_records_decode_in_order():
    sps = [S.encode_setpoint(k, [k, -k], [0.0, 0.0], [0.0, 0.0]) for k in range(5)]
    got = S.decode_setpoints(b"".join(sps))
    assert [sp.k for sp in got] == list(range(5))
    np.testing.assert_array_equal(got[3].position, [3.0, -3.0])
    ms = S.decode_measurements(b"".join(_measurement(k) for k in range(4)))
    assert [m.k for m in ms] == list(range(4))
    np.testing.assert_array_equal(ms[2].q_true, np.full(5, 2.0))
    # a single record is a batch of one; the single-record decoders refuse batches
    assert S.decode_setpoints(sps[0])[0].k == 0
    with pytest.raises(FlexinvError, match="more than one"):
        S.decode_setpoint(sps[0] + sps[1])
    with pytest.raises(FlexinvError, match="more than one"):
        S.decode_measurement(_measurement(0) + _measurement(1))


@pytest.mark.parametrize("cut", [1, 10, 30, 71])
def test_truncated_batch_is_rejected_whole(cut):
    data = b"".join(S.encode_setpoint(k, [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]) for k in (0, 1))
    with pytest.raises(FlexinvError, match="at byte 72"):
        S.decode_setpoints(data[:-cut])
    meas = _measurement(0) + _measurement(1)
    with pytest.raises(FlexinvError, match="record at byte"):
        S.decode_measurements(meas[:-cut])
