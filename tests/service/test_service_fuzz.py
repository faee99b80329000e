"""Hypothesis-generated malformed tasks through both transports: the service stays up and
every reply is a valid result or error document."""

from __future__ import annotations

import copy

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from service_helpers import (
    CART,
    cart_rigid,
    check_document,
    fuzz_base_tasks,
    http_request,
    json_slots,
    zenoh_request,
)
from service_helpers import json_values as service_json_values

from flexinv.schemas import json_io

BASES = tuple(fuzz_base_tasks())

json_values = service_json_values()



@st.composite
def malformed_tasks(draw) -> bytes:
    kind = draw(st.sampled_from(["mutate", "mutate", "mutate", "json", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=300))
    if kind == "json":
        return json_io.dumps(draw(json_values))
    task = copy.deepcopy(draw(st.sampled_from(BASES)))
    for _ in range(draw(st.integers(1, 3))):
        slots = json_slots(task)
        if not slots:
            break
        container, key = draw(st.sampled_from(slots))
        if isinstance(container, dict) and draw(st.booleans()):
            del container[key]
        else:
            container[key] = draw(json_values)
    return json_io.dumps(task)


@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck),
          derandomize=True)
@given(body=malformed_tasks())
def test_malformed_tasks_get_documents_on_both_transports(service, zsession, body):
    status, data, _ = http_request(service.http_url + "/v1/inversions", "POST", body)
    check_document(status == 200, data)
    assert status in (200, 400, 404, 413, 422, 504)
    ok, zdata = zenoh_request(zsession, f"flexinv/inversion/{CART}", body)
    check_document(ok, zdata)
    if ok:
        assert status == 200 and json_io.loads(zdata)["id"] == json_io.loads(data)["id"]


def test_service_still_up_after_fuzzing(service, zsession):
    status, data, _ = http_request(service.http_url + "/healthz")
    assert status == 200
    ok, zdata = zenoh_request(zsession, f"flexinv/inversion/{CART}", json_io.dumps(cart_rigid()))
    assert ok
    check_document(True, zdata)
