"""When the admission process starts (``service/app.py``, ``service/admission.py``): once
the workers have finished their warm-ups, so that its own warm-up does not compete with
theirs and with a fresh replica's first tasks for the cores; earlier only if a large
document needs it, which then starts it itself. A real service (one worker, warm-ups on,
HTTP on loopback) and a real admission process."""

from __future__ import annotations

import json
import threading

import pytest
from service_helpers import TOKEN, error_code, http_request, nlp_robot_task, wait_for

from flexinv.schemas import json_io
from flexinv.schemas.errors import FlexinvError
from flexinv.service.admission import AdmissionLimits, AdmissionProcess
from flexinv.service.app import Service
from flexinv.service.config import ServiceConfig

#: documents of at least this size go to the admission process [bytes]
LARGE = 4096


def test_the_admission_process_waits_for_warm_workers_unless_a_large_task_comes():
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh=False, workers=1, warmup=True,
                        store=None, http_token=TOKEN, replica_id="admission-start",
                        validate_process_bytes=LARGE)
    svc = Service(cfg)
    svc.start(wait=False)  # the transport answers before the worker is ready
    try:
        url = svc.http_url + "/v1/inversions"
        answers: list = []
        # queued before the worker's READY: the worker takes it before all but at most one
        # of its warm-up tasks, and stays on it for seconds (IPOPT on a fine mesh)
        slow = threading.Thread(target=lambda: answers.append(http_request(
            url, "POST", json_io.dumps(nlp_robot_task(intervals=400, solver="ipopt")))))
        slow.start()
        wait_for(lambda: svc.pool.running == 1)
        assert not svc.pool.warm.is_set()
        assert svc._admission._executor is None, "started before the workers were warm"

        # a large document while the workers warm: it starts the admission process, which
        # refuses its unknown field (the serve process never parses it)
        task = nlp_robot_task()
        task["unknown_field"] = "x" * LARGE
        status, data, _ = http_request(url, "POST", json_io.dumps(task))
        assert status == 400 and error_code(data) == "invalid_task"
        assert "unknown_field" in json.loads(data)["error"]["message"]
        assert svc._admission._executor is not None
        assert not svc.pool.warm.is_set()  # the worker is still on the slow task

        slow.join(300)
        assert answers and answers[0][0] == 200, answers[:1]
        wait_for(svc.pool.warm.is_set)  # the rest of the warm-ups, then the report
    finally:
        svc.close()
    assert svc._admission._executor is None


def test_warm_workers_start_the_admission_process():
    cfg = ServiceConfig(http="127.0.0.1:0", zenoh=False, workers=1, warmup=True,
                        store=None, http_token=TOKEN, replica_id="admission-warm",
                        validate_process_bytes=LARGE)
    with Service(cfg) as svc:
        wait_for(svc.pool.warm.is_set)
        wait_for(lambda: svc._admission._executor is not None)
        task = nlp_robot_task()
        task["unknown_field"] = "x" * LARGE
        status, data, _ = http_request(svc.http_url + "/v1/inversions", "POST",
                                       json_io.dumps(task))
        assert status == 400 and error_code(data) == "invalid_task"


def test_a_closed_admission_process_does_not_start_again():
    proc = AdmissionProcess(AdmissionLimits(1 << 20, 30.0, 100_001, 60.0))
    proc.close()
    proc.start()
    assert proc._executor is None
    with pytest.raises(FlexinvError) as info:
        proc.admit(b"{}", None, 10.0)
    assert info.value.code == "busy"
