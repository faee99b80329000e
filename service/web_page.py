"""The results page of the HTTP transport: the stored results in a browser.

Routes (``GET`` and ``HEAD``, behind the same bearer token as the API)::

    /                      the stored results, newest first, one page of them; filters
                           model, method, kind, status (exact), page (from 1), per (1..100)
    /results/<id>          one result: its summary, its charts (SVG), its downloads
    /results/<id>.json     the result document (as GET /v1/inversions/<id>), as a download
    /results/<id>.csv      its signals as CSV (InversionResult.to_csv), as a download

Everything is written on the server: the charts are SVG (:mod:`flexinv.service.web_plots`),
the one script (a filter of the rows shown) and the style sheet are inline and allowed by
their hashes in the Content-Security-Policy, so that nothing is loaded from elsewhere and
a text of a document (a task's name) that slipped through unescaped could still run no
script. Every text that comes from a document or a request is escaped.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import math
import time
from html import escape
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlencode

from flexinv.schemas.errors import FlexinvError

if TYPE_CHECKING:
    from flexinv.service.app import Service

__all__ = ["PAGE_SIZE", "PAGE_SIZE_MAX", "respond"]

#: results listed on one page by default, and at most (``per``)
PAGE_SIZE, PAGE_SIZE_MAX = 25, 100
#: query parameters of ``/``
_PARAMS = ("model", "method", "kind", "status", "page", "per")
_RESULT = "/results/"

_STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:1.2em 2em;color:#222}
h1{font-size:1.4em;margin:0 0 .4em}h2{font-size:1.1em;margin:1.2em 0 .4em}
table{border-collapse:collapse}td,th{padding:.25em .6em;border-bottom:1px solid #ddd;
text-align:left;vertical-align:top}th{background:#f4f4f4}td.num{text-align:right}
.ok{color:#060}.bad{color:#b00}.glance{display:flex;flex-wrap:wrap;gap:.5em 1.6em;
background:#f7f7f7;padding:.5em .8em;border:1px solid #ddd;margin-bottom:1em}
.glance b{font-weight:600}form{margin:.6em 0}label{margin-right:.8em}
.charts{display:flex;flex-wrap:wrap;gap:1em}.charts svg{border:1px solid #eee;background:#fff}
code{font-size:.92em}.muted{color:#777}nav a{margin-right:1em}
#results td{white-space:nowrap}#results td.name{white-space:normal;max-width:18em;
overflow-wrap:anywhere}
"""

_SCRIPT = """
(function () {
  var quick = document.getElementById('quick');
  if (quick) {
    var rows = document.querySelectorAll('#results tbody tr');
    var shown = document.getElementById('shown');
    var apply = function () {
      var words = quick.value.toLowerCase().split(/\\s+/).filter(Boolean), n = 0;
      rows.forEach(function (tr) {
        var text = tr.textContent.toLowerCase();
        var keep = words.every(function (w) { return text.indexOf(w) >= 0; });
        tr.hidden = !keep;
        if (keep) { n += 1; }
      });
      shown.textContent = String(n);
    };
    quick.addEventListener('input', apply);
    apply();
  }
  document.querySelectorAll('#filters select').forEach(function (s) {
    s.addEventListener('change', function () { s.form.submit(); });
  });
})();
"""


def _hash(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"


#: the page may load nothing but itself: the inline style and script by their hashes
CSP = (f"default-src 'none'; style-src {_hash(_STYLE)}; script-src {_hash(_SCRIPT)}; "
       "img-src 'self' data:; form-action 'self'; base-uri 'none'; frame-ancestors 'none'")
_HEADERS = {"Content-Security-Policy": CSP, "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer", "Cache-Control": "no-store"}
_HTML = "text/html; charset=utf-8"

Reply = tuple[int, bytes, str, dict[str, str]]


def respond(svc: Service, path: str, query: str) -> Reply:
    """Answer a page route: (HTTP status, body, content type, headers).

    Parameters
    ----------
    svc : Service
        The service (its store, health and metrics).
    path : str
        ``/`` or ``/results/...`` (the request path without its query).
    query : str
        The query string (without ``?``).
    """
    svc.metrics.request("http", "page")
    try:
        if path == "/":
            return _ok(_index(svc, _query(query)))
        rest = path[len(_RESULT):]
        rid, dot, ext = rest.partition(".")
        if query:
            raise FlexinvError("invalid_task", "a result's page takes no query parameters",
                               "/query")
        answer = svc.lookup(rid, "http")
        if not answer.ok:
            code = json.loads(answer.body)["error"]
            return _page_error(answer.status, code["code"], code["message"])
        if not dot:
            return _ok(_result_page(svc, answer.body))
        name = f"flexinv-{rid[:12]}"
        if ext == "json":
            return (200, answer.body, "application/json",
                    {**_HEADERS, "Content-Disposition": f'attachment; filename="{name}.json"'})
        if ext == "csv":
            buf = io.StringIO()
            _decode(answer.body).to_csv(buf)
            return (200, buf.getvalue().encode(), "text/csv; charset=utf-8",
                    {**_HEADERS, "Content-Disposition": f'attachment; filename="{name}.csv"'})
        raise FlexinvError("not_found", f"no route GET {path[:200]}")
    except FlexinvError as exc:
        svc.metrics.error("http", exc.code)
        return _page_error(exc.http_status, exc.code, str(exc))


def _ok(body: str) -> Reply:
    return 200, body.encode(), _HTML, dict(_HEADERS)


def _page_error(status: int, code: str, message: str) -> Reply:
    body = _document("flexinv: error", f'<h1>{escape(code)}</h1><p>{escape(message)}</p>'
                                       '<p><a href="/">all results</a></p>')
    return status, body.encode(), _HTML, dict(_HEADERS)


def _document(title: str, body: str) -> str:
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<title>{escape(title)}</title><link rel="icon" href="data:,">'
            f'<style>{_STYLE}</style></head>'
            f'<body>{body}<script>{_SCRIPT}</script></body></html>')


def _query(query: str) -> dict[str, Any]:
    """The index's parameters, checked: filters (empty means any), page and per."""
    try:
        raw = parse_qs(query, keep_blank_values=True, strict_parsing=False,
                       max_num_fields=len(_PARAMS) * 2)
    except ValueError as exc:
        raise FlexinvError("invalid_task", f"query: {exc}", "/query") from exc
    unknown = sorted(set(raw) - set(_PARAMS))
    if unknown:
        raise FlexinvError("invalid_task", f"unknown query parameter {unknown[0][:40]!r} "
                                           f"(known: {', '.join(_PARAMS)})", "/query")
    out: dict[str, Any] = {"filters": {}, "page": 1, "per": PAGE_SIZE}
    for key, values in raw.items():
        if len(values) > 1:
            raise FlexinvError("invalid_task", f"query parameter {key!r} given twice",
                               f"/query/{key}")
        value = values[0]
        if key in ("page", "per", "status"):
            if value == "" and key == "status":
                continue
            if not value.isascii() or not value.lstrip("-").isdigit() or len(value) > 9:
                raise FlexinvError("invalid_task", f"query parameter {key!r} must be an "
                                                   f"integer, got {value[:40]!r}",
                                   f"/query/{key}")
            number = int(value)
            if key == "status":
                out["filters"]["status"] = number
            elif key == "page" and number < 1:
                raise FlexinvError("invalid_task", "query parameter 'page' counts from 1",
                                   "/query/page")
            elif key == "per" and not 1 <= number <= PAGE_SIZE_MAX:
                raise FlexinvError("invalid_task", f"query parameter 'per' must be 1 to "
                                                   f"{PAGE_SIZE_MAX}", "/query/per")
            else:
                out[key] = number
        elif value != "":
            out["filters"][key] = value[:200]
    return out


def _glance(svc: Service) -> str:
    """The service's health and metrics in one strip."""
    h = svc.health()
    m = svc.metrics.snapshot()
    g = m["gauges"]
    store = (f"{int(g.get('store_results', 0))} results, {_size(g.get('store_bytes', 0))}"
             if h["store"] else "off")
    mean = m["solve_mean_s"]
    errors = sum(m["errors"].values())
    worst = ", ".join(f"{escape(k)} {v}" for k, v in
                      sorted(m["errors"].items(), key=lambda kv: -kv[1])[:3])
    cells = [
        ("health", f'<span class="{"ok" if h["status"] == "ok" else "bad"}">'
                   f'{escape(h["status"])}</span>{" (busy)" if h["busy"] else ""}'),
        ("replica", f'{escape(str(h["replica"]))} <span class="muted">'
                    f'{escape(str(h["version"]))}</span>'),
        ("workers", f'{h["workers_alive"]} of {h["workers"]} alive, {h["running"]} running'),
        ("queue", f'{h["queue_depth"]} waiting'),
        ("store", store),
        ("tasks", f'{m["requests"].get("task", 0)} received, {m["cache_misses"]} solved'),
        ("store hits", f'{m["cache_hits"]} (tasks and lookups)'),
        ("solve time", f"{mean:.3g} s mean of {m['solves']}" if mean is not None else "none"),
        ("errors", f"{errors}" + (f" ({worst})" if errors else "")),
    ]
    items = "".join(f'<span data-glance="{k}"><b>{k}</b> {v}</span>' for k, v in cells)
    return (f'<div class="glance" id="glance">{items}<span><a href="/healthz">/healthz</a> '
            f'<a href="/metrics">/metrics</a></span></div>')


def _size(n: float) -> str:
    n = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


def _when(created: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(created))


_STATUS = {0: "converged", 1: "iteration limit", 2: "numerical failure", 3: "refused"}


def _status_cell(row: dict) -> str:
    if "status" not in row:
        return '<span class="muted">not summarised yet</span>'
    good = row.get("success") and row["status"] == 0
    return (f'<span class="{"ok" if good else "bad"}" title="{escape(row.get("message", ""))}">'
            f'{row["status"]} {escape(_STATUS.get(row["status"], ""))}</span>')


def _select(name: str, label: str, values: list, chosen: Any) -> str:
    opts = [f'<option value=""{"" if chosen is not None else " selected"}>any</option>']
    for v in values:
        sel = " selected" if chosen is not None and str(v) == str(chosen) else ""
        text = f"{v} {_STATUS.get(v, '')}".strip() if name == "status" else str(v)
        opts.append(f'<option value="{escape(str(v))}"{sel}>{escape(text)}</option>')
    return (f'<label>{escape(label)} <select name="{name}" id="f-{name}">{"".join(opts)}'
            f'</select></label>')


def _index(svc: Service, q: dict[str, Any]) -> str:
    filters, page, per = q["filters"], q["page"], q["per"]
    store = svc.store
    if store is None:
        rows, total, facets = [], 0, {k: [] for k in ("model", "method", "kind", "status")}
    else:
        rows, total = store.listing(filters, (page - 1) * per, per)
        facets = store.facets()
    pages = max(1, math.ceil(total / per))
    form = ('<form id="filters" method="get" action="/">'
            + _select("model", "model", facets["model"], filters.get("model"))
            + _select("method", "method", facets["method"], filters.get("method"))
            + _select("kind", "trajectory", facets["kind"], filters.get("kind"))
            + _select("status", "status", facets["status"], filters.get("status"))
            + f'<input type="hidden" name="per" value="{per}">'
            + '<button type="submit" id="apply">apply</button> <a href="/">clear</a></form>'
            + '<label>filter this page <input id="quick" type="search" '
              'placeholder="words in a row"></label> <span id="shown"></span> shown')
    body = []
    for row in rows:
        rid = escape(row["id"])
        name = row.get("name")
        body.append(
            f'<tr data-id="{rid}"><td><a href="{_RESULT}{rid}"><code>{rid[:12]}</code></a></td>'
            f'<td class="name">{escape(str(name)) if name is not None else ""}</td>'
            f'<td>{escape(row["model"])}</td><td>{escape(row.get("method", ""))}</td>'
            f'<td>{escape(row.get("kind", ""))}</td><td>{_when(row["created"])}</td>'
            f'<td>{_status_cell(row)}</td>'
            f'<td class="num">{row.get("samples", "")}</td>'
            f'<td class="num" title="stored compressed: {_size(row["stored_bytes"])}">'
            f'{_size(row["bytes"]) if "bytes" in row else ""}</td>'
            f'<td><a href="{_RESULT}{rid}.json">json</a> <a href="{_RESULT}{rid}.csv">csv</a>'
            f'</td></tr>')
    if store is None:
        empty = "This service keeps no result store (--no-store): no results are listed."
    else:
        empty = "No stored result matches." if filters else "No result is stored yet."
    table = ('<table id="results"><thead><tr><th>result</th><th>name</th><th>model</th>'
             '<th>method</th><th>trajectory</th><th>time</th><th>status</th><th>samples</th>'
             '<th>size</th><th>download</th></tr></thead><tbody>' + "".join(body)
             + '</tbody></table>') if rows else f'<p id="empty">{escape(empty)}</p>'
    first = (page - 1) * per + 1 if rows else 0
    nav = [f'<span id="count">{first} to {first + len(rows) - 1 if rows else 0} of {total}'
           f'</span>']
    keep = {**{k: v for k, v in filters.items()}, "per": per}
    if page > 1:
        nav.append(f'<a id="prev" href="/?{escape(urlencode({**keep, "page": page - 1}))}">'
                   f'previous</a>')
    if page < pages:
        nav.append(f'<a id="next" href="/?{escape(urlencode({**keep, "page": page + 1}))}">'
                   f'next</a>')
    return _document("flexinv results", '<h1>flexinv results</h1>' + _glance(svc) + form
                     + table + '<nav>' + " ".join(nav) + f' <span class="muted">page {page} '
                     f'of {pages}</span></nav>')


def _decode(data: bytes):
    from flexinv.schemas import json_io
    from flexinv.solvers.result import decode_result

    return decode_result(json_io.loads(data))


def _limits(svc: Service, model: str) -> dict[str, Any]:
    models = json.loads(svc.models_document())["models"]
    return next((m.get("limits", {}) for m in models if m.get("name") == model), {})


def _result_page(svc: Service, data: bytes) -> str:
    from flexinv.service.web_plots import result_charts

    res = _decode(data)
    task = res.task or {}
    model = str((task.get("model") or {}).get("name", ""))
    rid = escape(res.id or "")
    charts = result_charts(res, _limits(svc, model))
    diag = res.diagnostics
    facts = [("id", f"<code>{rid}</code>"), ("name", escape(str(task.get("name", "")))),
             ("model", escape(model)), ("method", escape(res.method)),
             ("trajectory", escape(str((task.get("trajectory") or {}).get("kind", "")))),
             ("status", _status_cell({"status": res.status, "success": res.success,
                                      "message": res.message})),
             ("message", escape(res.message)),
             ("samples", f"{res.n_samples}" + (f" ({res.t[0]:.4g} to {res.t[-1]:.4g} s)"
                                              if res.n_samples else "")),
             ("size", _size(len(data)))]
    for key, unit in (("preactuation_window", "s"), ("postactuation_window", "s"),
                      ("wall_time", "s")):
        if isinstance(diag.get(key), (int, float)):
            facts.append((key.replace("_", " "), f"{diag[key]:.4g} {unit}"))
    rows = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in facts)
    margins = diag.get("limit_margins")
    if isinstance(margins, dict) and margins:
        rows += "<tr><th>limit margins</th><td>" + ", ".join(
            f"{escape(str(k))} {v.get('margin', float('nan')):.4g} at "
            f"{v.get('time', float('nan')):.4g} s"
            for k, v in margins.items() if isinstance(v, dict)) + "</td></tr>"
    downloads = (f'<p><a id="dl-json" href="{_RESULT}{rid}.json">result document (JSON)</a> '
                 f'<a id="dl-csv" href="{_RESULT}{rid}.csv">signals (CSV)</a></p>')
    svgs = "".join(c.svg for c in charts)
    details = escape(json.dumps(diag, indent=1)[:20000])
    title = f"flexinv {res.method} on {model}"
    return _document(title, f'<nav><a href="/">all results</a></nav><h1>{escape(title)}</h1>'
                     f'<table id="facts">{rows}</table>{downloads}'
                     f'<h2>charts</h2><div class="charts" id="charts">{svgs}</div>'
                     f'<h2>diagnostics</h2><details><summary>all</summary><pre>{details}'
                     f'</pre></details>')
