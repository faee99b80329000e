"""The results page: in a real headless chromium against a real ``flexinv serve``, and over
plain HTTP against the shared service (its token, escaping, pagination, query checks);
the store's listing and the hand-written SVG charts."""

from __future__ import annotations

import csv
import io
import json
import re
import time
from html.parser import HTMLParser

import numpy as np
import pytest
from service_helpers import (
    TOKEN,
    cart_rigid,
    example,
    free_port,
    http_request,
    start_serve,
    stop,
    wait_healthy,
)
from webdriver import Browser, browser_missing

from flexinv.schemas import json_io
from flexinv.service.store import ResultStore, StoreWriter, compress, summary_of
from flexinv.service.web_plots import MAX_POINTS, Series, chart, motion_window
from flexinv.solvers.result import decode_result

#: a task name that runs script if any page interpolates it unescaped
HOSTILE = ('</td><script>window.pwned = 1</script><img src=x '
           'onerror="window.pwned = 2; document.title = \'pwned\'">"\'&amp;')


def _post(url: str, task: dict, token: str | None = None) -> dict:
    status, data, _ = http_request(url + "/v1/inversions", "POST",
                                   json.dumps(task).encode(), token=token)
    assert status == 200, data[:300]
    return json.loads(data)


def _rows(url: str, token: str | None = None, query: str = "") -> list[str]:
    status, body, _ = http_request(f"{url}/{query}", token=token)
    assert status == 200
    return re.findall(r'<tr data-id="([0-9a-f]{64})">', body.decode())


def _wait_rows(url: str, n: int, token: str | None = None) -> None:
    """The store is written off the answer's path: wait until ``n`` results are listed."""
    deadline = time.monotonic() + 30
    while len(_rows(url, token)) < n and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(_rows(url, token)) >= n


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A real ``flexinv serve`` (no token: loopback) with two stored results: the robot's
    exact line and its rigid line, the rigid one under a hostile name."""
    tmp = tmp_path_factory.mktemp("web")
    hport = free_port()
    proc = start_serve(tmp, "web", free_port(), hport, workers=1)
    try:
        wait_healthy(proc, hport)
        url = f"http://127.0.0.1:{hport}"
        rigid = example("line_rigid")
        rigid["name"] = HOSTILE
        docs = {"exact": _post(url, example("line_exact")), "rigid": _post(url, rigid)}
        _wait_rows(url, 2)
        yield url, docs, tmp
    finally:
        stop(proc)


class _Visible(HTMLParser):
    """Collects the text of each ``<td>`` of the results table."""

    def __init__(self):
        super().__init__()
        self.cells, self._in = [], False

    def handle_starttag(self, tag, attrs):
        if tag == "td":
            self._in = True
            self.cells.append("")

    def handle_endtag(self, tag):
        if tag == "td":
            self._in = False

    def handle_data(self, data):
        if self._in:
            self.cells[-1] += data


@pytest.mark.skipif(browser_missing() is not None, reason=browser_missing() or "")
def test_results_page_in_a_headless_browser(served):
    url, docs, tmp = served
    exact, rigid = docs["exact"], docs["rigid"]
    downloads = tmp / "downloads"
    downloads.mkdir()
    with Browser(free_port(), tmp / "profile") as b:
        b._session("POST", "/goog/cdp/execute", {
            "cmd": "Browser.setDownloadBehavior",
            "params": {"behavior": "allow", "downloadPath": str(downloads)}})
        b.get(url + "/")
        rows = b.find_all("#results tbody tr")
        assert sorted(b.attribute(r, "data-id") for r in rows) == sorted(
            [exact["id"], rigid["id"]])
        text = b.text(b.find("#results"))
        assert "exact" in text and "rigid" in text and "flexible_parallel_robot" in text
        # the hostile name is shown as text, and ran nothing
        assert HOSTILE in b.script(
            "return document.querySelector('#results').textContent")
        assert b.script("return window.pwned === undefined && document.title") == \
            "flexinv results"
        assert "health" in b.text(b.find("#glance")) and "ok" in b.text(b.find("#glance"))

        # the server-side filter: choosing a method submits the form (the page's script)
        b.select("#f-method", "rigid")
        assert b.wait(lambda: "method=rigid" in b.url)
        rows = b.find_all("#results tbody tr")
        assert [b.attribute(r, "data-id") for r in rows] == [rigid["id"]]
        # the filter of the rows shown (no request): words of a row
        b.get(url + "/")
        b.type(b.find("#quick"), "exact")
        shown = b.script("return Array.from(document.querySelectorAll('#results tbody tr'))"
                         ".filter(function (r) { return !r.hidden; })"
                         ".map(function (r) { return r.dataset.id; })")
        assert shown == [exact["id"]]
        assert b.text(b.find("#shown")) == "1"

        # open the exact result: its charts with the expected series
        b.click(b.find(f'tr[data-id="{exact["id"]}"] a'))
        assert b.wait(lambda: b.find_all("#charts svg"))
        charts = b.script(
            "var out = {}; document.querySelectorAll('#charts svg').forEach(function (s) {"
            " out[s.dataset.chart] = {"
            "  series: Array.from(s.querySelectorAll('polyline')).map(function (p) {"
            "   return [p.dataset.series, p.points.numberOfItems]; }),"
            "  limits: Array.from(s.querySelectorAll('[data-limit]')).map(function (l) {"
            "   return l.dataset.limit; }),"
            "  bands: Array.from(s.querySelectorAll('[data-band]')).map(function (r) {"
            "   return r.dataset.band; }),"
            "  marks: Array.from(s.querySelectorAll('[data-mark]')).map(function (m) {"
            "   return m.dataset.mark; }) }; }); return out;")
        # the result carries its drives' voltage demand: a chart with the model's supply
        assert set(charts) == {"path", "inputs", "actuators", "deflection", "voltage"}
        assert [s for s, _ in charts["voltage"]["series"]] == ["v_i1", "v_i2"]
        assert charts["voltage"]["limits"] == ["+72 V", "-72 V"]
        assert [s for s, _ in charts["path"]["series"]] == ["desired r_d", "predicted"]
        assert [s for s, _ in charts["inputs"]["series"]] == ["i1", "i2"]
        assert [s for s, _ in charts["deflection"]["series"]] == ["qe"]
        assert all(n > 100 for c in charts.values() for _, n in c["series"])
        assert charts["inputs"]["limits"] == ["+6 A", "-6 A"]  # the model's current limit
        assert charts["inputs"]["bands"] == ["desired motion", "preactuation",
                                             "postactuation"]
        assert charts["inputs"]["marks"] == ["inputs start"]
        png = b.screenshot()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"

        # the CSV download, by the browser
        b.click(b.find("#dl-csv"))
        name = f"flexinv-{exact['id'][:12]}.csv"
        assert b.wait(lambda: (downloads / name).exists()
                      and not list(downloads.glob("*.crdownload")))
    table = list(csv.reader(io.StringIO((downloads / name).read_text(encoding="utf-8"))))
    ref = io.StringIO()
    decode_result(exact).to_csv(ref)
    assert table == list(csv.reader(io.StringIO(ref.getvalue())))
    assert len(table) == 1 + exact["signals"]["t"]["shape"][0]


def test_the_page_follows_the_token_of_the_api(service):
    doc = _post(service.http_url, cart_rigid(end=0.031), token=TOKEN)
    service.flush()
    rid = doc["id"]
    for path in ("/", f"/results/{rid}", f"/results/{rid}.json", f"/results/{rid}.csv"):
        status, body, headers = http_request(service.http_url + path, token=None)
        assert status == 401 and json.loads(body)["error"]["code"] == "unauthorized", path
        status, body, headers = http_request(service.http_url + path, token="wrong")
        assert status == 401, path
        status, body, headers = http_request(service.http_url + path)
        assert status == 200, path
        assert "default-src 'none'" in headers["Content-Security-Policy"]
    status, body, headers = http_request(f"{service.http_url}/results/{rid}.json")
    assert json.loads(body) == doc
    assert headers["Content-Disposition"] == f'attachment; filename="flexinv-{rid[:12]}.json"'


def test_the_page_escapes_what_a_document_says(service):
    doc = _post(service.http_url, cart_rigid(end=0.032, name=HOSTILE,
                                             meta={"<u>": "<script>x</script>"}), TOKEN)
    service.flush()
    for path in ("/?model=cart_flexible_beam&per=100", f"/results/{doc['id']}"):
        status, body, _ = http_request(service.http_url + path)
        html = body.decode()
        assert status == 200
        # the only script element is the page's own, and no markup of the name survives
        assert html.count("<script>") == 1 and "<img" not in html and "<u>" not in html
        parser = _Visible()
        parser.feed(html)
        assert HOSTILE in parser.cells, path


def test_the_page_is_paginated_and_checks_its_query(service):
    ids = {_post(service.http_url, cart_rigid(end=0.04 + k * 1e-3), TOKEN)["id"]
           for k in range(3)}
    service.flush()
    status, body, _ = http_request(service.http_url + "/?method=rigid&kind=line&per=100")
    every = re.findall(r'<tr data-id="([0-9a-f]{64})">', body.decode())
    assert ids <= set(every)
    seen = []
    for page in range(1, len(every) + 1):
        rows = _rows(service.http_url, TOKEN, f"?method=rigid&kind=line&per=1&page={page}")
        assert len(rows) == 1
        seen += rows
    assert seen == every  # the pages partition the listing, newest first
    status, body, _ = http_request(service.http_url + f"/?method=rigid&kind=line&per=1"
                                                      f"&page={len(every) + 1}")
    assert status == 200 and 'id="empty"' in body.decode()
    status, body, _ = http_request(service.http_url + "/?method=rigid&kind=line&per=1")
    assert f"1 to 1 of {len(every)}" in body.decode() and 'id="next"' in body.decode()
    assert _rows(service.http_url, TOKEN, "?method=no_such_method") == []
    for query, field in (("?per=101", "per"), ("?per=0", "per"), ("?page=0", "page"),
                         ("?status=ok", "status"), ("?colour=red", "colour"),
                         ("?page=1&page=2", "page")):
        status, body, _ = http_request(service.http_url + "/" + query)
        assert status == 400, query
        assert field in body.decode(), query
    status, body, _ = http_request(service.http_url + "/results/" + "0" * 64)
    assert status == 404
    status, body, _ = http_request(service.http_url + "/results/not-an-id")
    assert status == 400


def test_store_listing_filters_and_summarises_old_results(tmp_path):
    docs = [{"method": m, "status": 0, "success": True, "message": "ok",
             "task": {"trajectory": {"kind": k}, "name": f"n{j}"},
             "signals": {"t": {"shape": [10 + j]}}, "diagnostics": {"horizon": [0, 1]}}
            for j, (m, k) in enumerate([("exact", "line"), ("rigid", "line"),
                                        ("rigid", "circle")])]
    with ResultStore(tmp_path / "s.sqlite3", 1 << 20) as store:
        for j, doc in enumerate(docs):
            data = json_io.dumps(doc)
            summary = summary_of(doc, len(data)) if j < 2 else None  # the third: an old one
            assert store.put(f"{j:064x}", "m", compress(data), summary)
            time.sleep(0.01)  # distinct creation times: newest first is well defined
        rows, total = store.listing({"method": "rigid"})
        assert total == 1 and [r["id"] for r in rows] == [f"{1:064x}"]
        assert rows[0]["samples"] == 11 and rows[0]["name"] == "n1"
        rows, total = store.listing({}, offset=0, limit=2)
        assert total == 3 and [r["id"] for r in rows] == [f"{2:064x}", f"{1:064x}"]
        assert "method" not in rows[0]  # not summarised yet
        assert store.unsummarised() == [f"{2:064x}"]
        writer = StoreWriter(store)  # adds the missing summaries on a thread of its own
        deadline = time.monotonic() + 10
        while store.unsummarised() and time.monotonic() < deadline:
            time.sleep(0.02)
        writer.close()
        rows, total = store.listing({"method": "rigid", "kind": "circle", "status": 0})
        assert total == 1 and rows[0]["name"] == "n2"
        assert store.facets() == {"model": ["m"], "method": ["exact", "rigid"],
                                  "kind": ["circle", "line"], "status": [0]}


def test_svg_chart_keeps_peaks_and_escapes_labels():
    t = np.linspace(0.0, 2.0, 40001)
    y = np.sin(3 * t)
    y[12345] = 7.5  # a one-sample spike must survive the thinning
    svg = chart("c", "<t>", "t [s]", "y", [Series('<a href="x">', t, y)]).svg
    points = re.search(r'<polyline [^>]*points="([^"]+)"', svg).group(1).split()
    assert len(points) <= MAX_POINTS
    ys = [float(p.split(",")[1]) for p in points]
    # the spike is the top of the plot: the smallest pixel y, above the sine's
    assert min(ys) < sorted(ys)[1] - 10
    assert "<t>" not in svg and "&lt;t&gt;" in svg and '<a href' not in svg


def test_motion_window_of_a_ramp():
    t = np.arange(0.0, 2.0005, 0.0005)
    x = np.clip((t - 0.5) / 0.8, 0.0, 1.0)
    window = motion_window(t, np.column_stack([x, -x]))
    assert window == pytest.approx((0.5, 1.3), abs=1e-3)
    assert motion_window(t, np.ones((t.size, 2))) is None


def test_voltage_chart_when_the_document_carries_one():
    from flexinv.service.web_plots import result_charts

    t = np.linspace(0.0, 1.0, 201)
    n = t.size
    res = decode_result(_tiny_result(t))
    assert "voltage" not in {c.key for c in result_charts(res, {"voltage": 72.0})}
    res.diagnostics["voltage"] = {"names": ["v1"], "values": (40 * np.sin(6 * t))[:, None]
                                  .tolist()}
    charts = {c.key: c.svg for c in result_charts(res, {"voltage": 72.0, "current": 6.0})}
    assert 'data-series="v1"' in charts["voltage"]
    assert re.findall(r'data-limit="([^"]+)"', charts["voltage"]) == ["+72 V", "-72 V"]
    res.diagnostics["voltage"]["values"] = [[0.0]] * (n - 1)  # not one per sample: ignored
    assert "voltage" not in {c.key for c in result_charts(res, {})}


def _tiny_result(t: np.ndarray) -> dict:
    """A result document of the cart's shape (one input, one output) on the times ``t``."""
    from flexinv.schemas.json_io import encode_array

    n, x = t.size, 0.05 * np.clip(t - 0.2, 0, 0.5) / 0.5
    q = np.column_stack([x, np.zeros(n)])
    sig = {"t": t, "q": q, "qd": np.gradient(q, t, axis=0), "qdd": np.zeros((n, 2)),
           "u": np.gradient(np.gradient(x, t), t)[:, None], "lambda": np.zeros((n, 0)),
           "r": x[:, None], "r_desired": x[:, None]}
    return {"schema": "flexinv.result/1", "id": "0" * 64, "task": cart_rigid(),
            "success": True, "status": 0, "message": "ok", "method": "rigid",
            "names": {"q": ["s", "qe"], "u": ["i"], "r": ["x"], "actuated": ["s"]},
            "diagnostics": {}, "signals": {k: encode_array(v) for k, v in sig.items()}}
