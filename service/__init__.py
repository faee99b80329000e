"""flexinv.service: the trajectory service over Zenoh and HTTP.

:class:`Service` (context manager) ties together the worker pool
(:mod:`~flexinv.service.workers`, whose processes run
:mod:`~flexinv.service.worker_process`, behind the fair queue of
:mod:`~flexinv.service.fair_queue`), the result store (:mod:`~flexinv.service.store`), the
metrics and the two transports (:mod:`~flexinv.service.zenoh_server`,
:mod:`~flexinv.service.http_server`); :class:`ServiceConfig` documents every limit.
"""

from flexinv.service.config import ServiceConfig

__all__ = ["Service", "ServiceConfig"]


def __getattr__(name: str):
    if name == "Service":  # imports the solvers (CasADi): only when asked for
        from flexinv.service.app import Service

        return Service
    raise AttributeError(name)
