"""A minimal W3C WebDriver client (urllib) for Debian's chromium and chromedriver.

Enough for the results-page test: open a URL, find elements by CSS, click, type, read
text and attributes, run a script, take a screenshot. No selenium: chromedriver speaks
JSON over HTTP, and every request here has a timeout.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
#: the flags that keep a headless chromium quiet and off the network but for the page
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage",
                  "--hide-scrollbars")
_ELEMENT = "element-6066-11e4-a52e-4f735466cecf"  # the W3C web element key
TIMEOUT = 60.0


def browser_missing() -> str | None:
    """Why the browser test cannot run here, or None."""
    for exe in (CHROMIUM, CHROMEDRIVER):
        if shutil.which(exe) is None:
            return (f"{exe} is missing (Debian: apt-get install chromium chromium-driver; "
                    f"make test installs them where apt-get exists)")
    return None


class WebDriverError(RuntimeError):
    pass


class Browser:
    """One headless chromium session through chromedriver (a context manager)."""

    def __init__(self, port: int, profile: Path, size: tuple[int, int] = (1250, 900)):
        self.base = f"http://127.0.0.1:{port}"
        self.proc = subprocess.Popen([CHROMEDRIVER, f"--port={port}"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            self._wait_ready()
            args = [*CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                    f"--window-size={size[0]},{size[1]}"]
            caps = {"capabilities": {"alwaysMatch": {
                "browserName": "chrome", "goog:chromeOptions": {"binary": CHROMIUM,
                                                               "args": args}}}}
            self.sid = self._call("POST", "/session", caps)["sessionId"]
        except BaseException:
            self._stop()
            raise

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            try:
                if self._call("GET", "/status").get("ready"):
                    return
            except OSError:
                pass
            time.sleep(0.1)
        raise WebDriverError("chromedriver did not start")

    def _call(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=TIMEOUT) as resp:
                answer = json.loads(resp.read())
        except urllib.error.HTTPError as exc:
            with exc:
                raise WebDriverError(exc.read().decode(errors="replace")[:500]) from None
        return answer.get("value", answer)

    def _session(self, method: str, path: str, body: dict | None = None):
        return self._call(method, f"/session/{self.sid}{path}", body)

    # ------------------------------------------------------------------ commands
    def get(self, url: str) -> None:
        self._session("POST", "/url", {"url": url})

    @property
    def url(self) -> str:
        return self._session("GET", "/url")

    def find_all(self, css: str) -> list[str]:
        found = self._session("POST", "/elements", {"using": "css selector", "value": css})
        return [e[_ELEMENT] for e in found]

    def find(self, css: str) -> str:
        found = self.find_all(css)
        if not found:
            raise WebDriverError(f"no element matches {css!r}")
        return found[0]

    def click(self, element: str) -> None:
        self._session("POST", f"/element/{element}/click", {})

    def type(self, element: str, text: str) -> None:
        self._session("POST", f"/element/{element}/value", {"text": text})

    def text(self, element: str) -> str:
        return self._session("GET", f"/element/{element}/text")

    def attribute(self, element: str, name: str) -> str | None:
        return self._session("GET", f"/element/{element}/attribute/{name}")

    def script(self, source: str, *args):
        return self._session("POST", "/execute/sync", {"script": source, "args": list(args)})

    def select(self, css: str, value: str) -> None:
        """Choose the option of value ``value`` of the select ``css`` (by clicking it)."""
        self.click(self.find(f'{css} option[value="{value}"]'))

    def wait(self, predicate, timeout: float = 30.0):
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value or time.monotonic() > deadline:
                return value
            time.sleep(0.1)

    def screenshot(self) -> bytes:
        return base64.b64decode(self._session("GET", "/screenshot"))

    def _stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)

    def close(self) -> None:
        try:
            self._session("DELETE", "")
        except (OSError, WebDriverError):
            pass
        self._stop()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
