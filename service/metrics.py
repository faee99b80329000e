"""Counters, gauges and the solve-time histogram, rendered in the Prometheus text format."""

from __future__ import annotations

import bisect
import threading
from collections import Counter
from collections.abc import Callable

__all__ = ["SOLVE_BUCKETS", "Metrics"]

#: upper bounds [s] of the solve-time histogram buckets
SOLVE_BUCKETS: tuple[float, ...] = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
                                    30.0, 60.0, 120.0)


def _labels(**kv: str) -> str:
    inner = ",".join(f'{k}="{_escape(v)}"' for k, v in kv.items())
    return "{" + inner + "}" if inner else ""


def _escape(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


class Metrics:
    """Thread-safe service metrics."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.requests: Counter[tuple[str, str]] = Counter()  # (transport, kind)
        self.errors: Counter[tuple[str, str]] = Counter()  # (transport, code)
        self.cache_hits = 0
        self.cache_misses = 0
        self.coalesced = 0
        self.peers: Counter[str] = Counter()  # outcome of the result space
        self._buckets = [0] * (len(SOLVE_BUCKETS) + 1)
        self._solve_sum = 0.0
        self._solve_count = 0
        self.gauges: dict[str, Callable[[], float]] = {}

    def request(self, transport: str, kind: str) -> None:
        with self._lock:
            self.requests[(transport, kind)] += 1

    def error(self, transport: str, code: str) -> None:
        with self._lock:
            self.errors[(transport, code)] += 1

    def hit(self) -> None:
        with self._lock:
            self.cache_hits += 1

    def miss(self) -> None:
        with self._lock:
            self.cache_misses += 1

    def coalesce(self) -> None:
        with self._lock:
            self.coalesced += 1

    def peer(self, outcome: str) -> None:
        """Count an outcome of the one result space: ``store`` (a miss found in another
        replica's store), ``forwarded`` (solved by the replica that claimed it),
        ``served``/``absent`` (another replica's lookup answered, or not, from here)."""
        with self._lock:
            self.peers[outcome] += 1

    def solve_time(self, seconds: float) -> None:
        with self._lock:
            self._buckets[bisect.bisect_left(SOLVE_BUCKETS, seconds)] += 1
            self._solve_sum += seconds
            self._solve_count += 1

    def snapshot(self) -> dict:
        """The counters at a glance (the results page): requests and errors summed over
        the transports, cache hits and misses, solves and their mean time [s], gauges."""
        with self._lock:
            requests, errors = Counter(), Counter()
            for (_, kind), n in self.requests.items():
                requests[kind] += n
            for (_, code), n in self.errors.items():
                errors[code] += n
            out = {"requests": dict(sorted(requests.items())),
                   "errors": dict(sorted(errors.items())), "cache_hits": self.cache_hits,
                   "cache_misses": self.cache_misses, "coalesced": self.coalesced,
                   "solves": self._solve_count,
                   "solve_mean_s": (self._solve_sum / self._solve_count
                                    if self._solve_count else None)}
            gauges = dict(self.gauges)
        out["gauges"] = {name: gauges[name]() for name in sorted(gauges)}
        return out

    def render(self) -> str:
        """The metrics in the Prometheus text exposition format (version 0.0.4)."""
        out: list[str] = []
        with self._lock:
            out += ["# HELP flexinv_requests_total Requests received, by transport and kind.",
                    "# TYPE flexinv_requests_total counter"]
            for (transport, kind), n in sorted(self.requests.items()):
                out.append(f"flexinv_requests_total{_labels(transport=transport, kind=kind)} "
                           f"{n}")
            out += ["# HELP flexinv_errors_total Error answers, by transport and error code.",
                    "# TYPE flexinv_errors_total counter"]
            for (transport, code), n in sorted(self.errors.items()):
                out.append(f"flexinv_errors_total{_labels(transport=transport, code=code)} {n}")
            out += ["# HELP flexinv_cache_hits_total Tasks answered from the result store.",
                    "# TYPE flexinv_cache_hits_total counter",
                    f"flexinv_cache_hits_total {self.cache_hits}",
                    "# HELP flexinv_cache_misses_total Tasks sent to a worker.",
                    "# TYPE flexinv_cache_misses_total counter",
                    f"flexinv_cache_misses_total {self.cache_misses}",
                    "# HELP flexinv_coalesced_total Tasks joined to an identical task in "
                    "flight.",
                    "# TYPE flexinv_coalesced_total counter",
                    f"flexinv_coalesced_total {self.coalesced}",
                    "# HELP flexinv_peer_total Tasks of the one result space, by outcome: "
                    "found in another replica's store, forwarded to the replica solving it, "
                    "and other replicas' lookups served or absent here.",
                    "# TYPE flexinv_peer_total counter"]
            for outcome in ("store", "forwarded", "served", "absent"):
                out.append(f"flexinv_peer_total{_labels(outcome=outcome)} "
                           f"{self.peers[outcome]}")
            out += [
                    "# HELP flexinv_solve_seconds Time a worker took per task.",
                    "# TYPE flexinv_solve_seconds histogram"]
            cumulative = 0
            for bound, n in zip(SOLVE_BUCKETS, self._buckets, strict=False):
                cumulative += n
                out.append(f'flexinv_solve_seconds_bucket{{le="{bound:g}"}} {cumulative}')
            cumulative += self._buckets[-1]
            out += [f'flexinv_solve_seconds_bucket{{le="+Inf"}} {cumulative}',
                    f"flexinv_solve_seconds_sum {self._solve_sum:.6f}",
                    f"flexinv_solve_seconds_count {self._solve_count}"]
            gauges = dict(self.gauges)
        for name in sorted(gauges):
            kind = "counter" if name.endswith("_total") else "gauge"
            out += [f"# HELP flexinv_{name} {GAUGE_HELP.get(name, name)}",
                    f"# TYPE flexinv_{name} {kind}", f"flexinv_{name} {gauges[name]():g}"]
        return "\n".join(out) + "\n"


#: help text of the gauges the service registers
GAUGE_HELP = {
    "queue_depth": "Tasks waiting for a worker.",
    "tasks_running": "Tasks being solved.",
    "workers_alive": "Worker processes alive.",
    "worker_restarts_total": "Worker processes replaced (timeouts, crashes, idle deaths).",
    "queued_bytes": "Bytes of the task documents waiting for a worker.",
    "tasks_abandoned_total": "Queued tasks dropped unsolved: every requester had gone.",
    "document_builds_total": "Models the workers built from model documents (warm-ups, and "
                             "requests that found their document's model cold).",
    "models_warmed_total": "Served model documents warmed up, summed over the workers.",
    "http_connections": "HTTP connections being served.",
    "store_results": "Results in the result store.",
    "store_bytes": "Compressed size of the result store [bytes].",
    "store_errors_total": "Result store operations that failed.",
}
