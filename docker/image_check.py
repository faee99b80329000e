"""``make image-check``: build the runtime image with podman, run it in both roles on
loopback, check a result; print the image size, the build time and the time to the first
answer (not part of the test suite: it takes minutes and needs podman and root).

Where no registry is reachable, the base image ``python:3.11-slim`` is stood in for by a
Debian bookworm root file system made with debootstrap (its python3 is 3.11) and imported
under that name. podman runs with ``--runtime runc`` (crun refuses hybrid cgroup hosts) and
builds with ``--format docker`` (the OCI format drops the HEALTHCHECK).

    python docker/image_check.py [--tag flexinv:check] [--keep]

Exit 0 when every check passed (or podman is missing: skipped, said on stderr), 1 if not.
"""

from __future__ import annotations

import argparse
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BASE = "python:3.11-slim"
ROOTFS = ROOT / "build" / "image" / "rootfs"
PODMAN = ["podman", "--runtime", "runc"]
#: the limits podman must set on these hosts (its defaults, above the hard limits of the
#: session, are refused): open files for builds and runs, processes for runs
ULIMIT = ["--ulimit", "nofile=20000:20000"]
RUN_ULIMIT = [*ULIMIT, "--ulimit", "nproc=4096:4096"]
HOST_CA = Path("/etc/ssl/certs/ca-certificates.crt")
DEV_TOOLS = ("pytest", "hypothesis", "atheris", "ruff", "matplotlib")


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(*args: str, check: bool = True, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(list(args), check=check, text=True, capture_output=True, **kw)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_base() -> None:
    """Import the debootstrap stand-in of the base image unless an image has its name."""
    if run(*PODMAN, "image", "exists", BASE, check=False).returncode == 0:
        return
    if not (ROOTFS / "usr" / "bin" / "python3").exists():
        if shutil.which("debootstrap") is None:
            raise SystemExit("no base image and no debootstrap (apt-get install debootstrap)")
        say(f"debootstrap bookworm into {ROOTFS} (a few minutes)")
        ROOTFS.parent.mkdir(parents=True, exist_ok=True)
        run("debootstrap", "--variant=minbase",
            "--include=python3,python3-pip,python3-venv,ca-certificates", "bookworm",
            str(ROOTFS), "http://deb.debian.org/debian")
    # the stand-in trusts what this machine trusts (a network may inspect TLS with a CA
    # of its own), as an image pulled here would be given
    bundle = ROOTFS / "etc" / "ssl" / "certs" / "ca-certificates.crt"
    if HOST_CA.exists():
        bundle.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(HOST_CA, bundle)
    # as in python:3.11-slim: no package lists or caches
    for junk in ("var/lib/apt/lists", "var/cache/apt", "var/cache/debconf"):
        for path in (ROOTFS / junk).glob("*"):
            if path.is_file():
                path.unlink()
    say(f"importing {ROOTFS} as {BASE}")
    tar = subprocess.Popen(["tar", "-C", str(ROOTFS), "-c", "."], stdout=subprocess.PIPE)
    subprocess.run([*PODMAN, "import", "--change", 'CMD ["python3"]', "--change",
                    "ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt",
                    "-", BASE], stdin=tar.stdout, check=True, capture_output=True)
    tar.wait()


def wait_health(port: int, timeout: float) -> float:
    """Seconds until GET /healthz answers status ok (RuntimeError past ``timeout``)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
                if json.loads(r.read()).get("status") == "ok":
                    return time.monotonic() - t0
        except (OSError, ValueError):
            pass
        time.sleep(0.1)
    raise RuntimeError(f"/healthz on port {port} not ok within {timeout:g} s")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tag", default="flexinv:check")
    parser.add_argument("--keep", action="store_true", help="keep the image afterwards")
    args = parser.parse_args()
    if shutil.which("podman") is None:
        say("image-check skipped: podman is not installed (apt-get install podman runc)")
        return 0
    ensure_base()
    say("building the image")
    dangling = set(run(*PODMAN, "images", "-q", "--filter", "dangling=true").stdout.split())
    t0 = time.monotonic()
    build = subprocess.run([*PODMAN, "build", "--pull=never", "--no-cache", "--format", "docker",
                            *ULIMIT, "-t", args.tag, str(ROOT)],
                           text=True, capture_output=True)
    build_s = time.monotonic() - t0
    if build.returncode != 0:
        say(build.stdout[-6000:] + build.stderr[-6000:])
        say("image-check FAILED: the build failed")
        return 1
    size = int(run(*PODMAN, "image", "inspect", args.tag, "--format", "{{.Size}}").stdout)
    inspect = json.loads(run(*PODMAN, "image", "inspect", args.tag).stdout)[0]
    health = inspect.get("Healthcheck") or (inspect.get("Config") or {}).get("Healthcheck")
    failures: list[str] = []
    if not health:
        failures.append("the image has no HEALTHCHECK")
    py = [*PODMAN, "run", "--rm", *RUN_ULIMIT, "--network", "none", "--entrypoint",
          "/opt/flexinv/bin/python", args.tag]
    present = run(*py, "-c", "import importlib.util as u, sys; print(' '.join(m for m in "
                  f"{DEV_TOOLS!r} if u.find_spec(m)))").stdout.split()
    if present:
        failures.append(f"dev packages in the image: {', '.join(present)}")
    where = run(*py, "-c", "import flexinv, pathlib; print(pathlib.Path(flexinv.__file__)"
                ".parent)").stdout.strip()
    if "site-packages" not in where:
        failures.append(f"flexinv is not installed into site-packages ({where})")
    libs = int(run(*py, "-c", "from flexinv.solvers import codegen; "
                   "print(len(list(codegen.cache_dir().glob('*.so'))))").stdout.strip())
    if libs == 0:
        failures.append("no compiled functions in the image's cache")

    zport, hport = free_port(), free_port()
    names = [f"flexinv-check-router-{zport}", f"flexinv-check-replica-{hport}"]
    common = [*PODMAN, "run", "-d", "--network", "host", *RUN_ULIMIT,
              "-e", "FLEXINV_BIND=127.0.0.1"]
    figures: dict[str, float | int | str] = {}
    try:
        run(*common, "--name", names[0], "-e", f"FLEXINV_ZENOH_PORT={zport}", args.tag,
            "router")
        t_start = time.monotonic()
        run(*common, "--name", names[1], "-e", f"FLEXINV_HTTP_PORT={hport}",
            "-e", f"FLEXINV_ZENOH_PORT={free_port()}", args.tag, "replica",
            "--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{zport}",
            "--workers", "1")
        figures["healthz_s"] = wait_health(hport, 120)
        task = ROOT / "client" / "examples" / "line_exact.json"
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "result.json"
            submit = subprocess.run(
                [sys.executable, "-m", "flexinv.client.cli", "submit", str(task),
                 "--zenoh-mode", "client", "--zenoh-connect", f"tcp/127.0.0.1:{zport}",
                 "--timeout", "120", "-o", str(out)], text=True, capture_output=True)
            figures["first_answer_s"] = time.monotonic() - t_start
            if submit.returncode != 0:
                failures.append(f"submit through the router failed: {submit.stderr[-600:]}")
            else:
                failures += compare(out, task)
        for name in names:
            hc = run(*PODMAN, "healthcheck", "run", name, check=False)
            if hc.returncode != 0:
                failures.append(f"HEALTHCHECK of {name}: {hc.stdout}{hc.stderr}".strip())
        logs = run(*PODMAN, "logs", names[1], check=False).stderr
        if "compiling" in logs:
            failures.append("the replica compiled functions at start")
    finally:
        for name in names:
            run(*PODMAN, "rm", "-f", name, check=False)
        if not args.keep:
            run(*PODMAN, "rmi", args.tag, check=False)
        # the build stage's image, left untagged by this build (not any other)
        left = set(run(*PODMAN, "images", "-q", "--filter", "dangling=true").stdout.split())
        for image in sorted(left - dangling):
            run(*PODMAN, "rmi", image, check=False)
    figures.update(build_s=round(build_s, 1), size_mb=round(size / 1e6, 1),
                   compiled_libraries=libs)
    print(json.dumps(figures))
    for f in failures:
        say(f"FAILED: {f}")
    say("image-check " + ("FAILED" if failures else "passed") +
        f": image {size / 1e6:.0f} MB, build {build_s:.0f} s, /healthz after "
        f"{figures.get('healthz_s', float('nan')):.1f} s, first answer through the router "
        f"after {figures.get('first_answer_s', float('nan')):.1f} s from the replica's start")
    return 1 if failures else 0


def compare(result: Path, task: Path) -> list[str]:
    """The image's answer against this checkout's in-process solve of the same task."""
    import numpy as np

    from flexinv.solvers.result import InversionResult
    from flexinv.solvers.tasks import solve_task

    doc = json.loads(result.read_text())
    got = InversionResult.from_document(doc)
    solved = solve_task(json.loads(task.read_text()))
    want = solved.result
    out = []
    if doc.get("id") != solved.id:
        out.append(f"result id {str(doc.get('id'))[:12]} differs from the local "
                   f"{solved.id[:12]}")
    if got.u.shape != want.u.shape or not np.allclose(got.u, want.u, rtol=1e-6, atol=1e-9):
        out.append(f"currents differ by {np.max(np.abs(got.u - want.u)):.3g} A")
    return out


if __name__ == "__main__":
    sys.exit(main())
