"""Shared fixtures (the real bundled video and its EfficientNet-Lite0 features) and helpers for tests
that run ivm as processes or in this one: ``IVM``, ``clean_env``, ``wait_for``, ``run_ivm``."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import pytest
import torch
import yaml

from shared.certs import make_certs

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = Path("/usr/bin/chromium")
DATA = Path(__file__).parent / "data"
IVM = [sys.executable, "-m", "ivm"]  # the command line, as a process
# the suite's workers (``make test``: pytest-xdist) share the cores: torch threads divided among them, here
# and in the processes the tests start (threads that outnumber the cores spin: 20x slower, measured)
WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
THREADS = max(1, (os.cpu_count() or 2) // WORKERS)
if WORKERS > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(THREADS))
    torch.set_num_threads(THREADS)


def clean_env(*prefixes: str, **extra: str) -> dict[str, str]:
    """This process's environment without ``IVM_*`` settings (nor any of ``prefixes``), plus ``extra``:
    a process under test reads only the settings the test gives it."""
    drop = ("IVM_", *prefixes)
    return {**{k: v for k, v in os.environ.items() if not k.startswith(drop)}, **extra}


def wait_for(cond: Callable[[], object], timeout: float, what: str, procs: Iterable[subprocess.Popen] = (),
             poll: float = 0.1) -> None:
    """Poll ``cond`` until it is true; AssertionError naming ``what`` after ``timeout`` seconds, or at once
    when one of ``procs`` exits (with the end of its output where it was a pipe)."""
    end = time.monotonic() + timeout
    while not cond():
        for p in procs:
            if p.poll() is not None:
                tail = p.stdout.read()[-2000:] if p.stdout is not None and not p.stdout.closed else ""
                raise AssertionError(f"{what}: {' '.join(map(str, p.args[2:5]))} exited with {p.returncode} {tail}")
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(poll)


@pytest.fixture(scope="session")
def bikes() -> Path:
    from ivm.data import bundled_video
    return bundled_video("bikes.mp4")


@pytest.fixture(scope="session")
def lite0():
    from services.encoder import build_encoder
    torch.set_num_threads(THREADS)
    return build_encoder("efficientnet-lite0")


@pytest.fixture(scope="session", autouse=True)
def feature_cache(tmp_path_factory):
    """One folder of encoded clips for the whole run, shared by its workers (``-n``): a clip the tests replay
    (bikes.mp4, the recall cases' clips and views) is encoded once per run (``ivm/featcache.py``)."""
    from ivm.bench import recall
    from ivm.featcache import FeatureCache
    base = tmp_path_factory.getbasetemp()
    cache = FeatureCache((base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "features")
    recall.CACHE = cache
    every, recall.RECALL_EVERY = recall.RECALL_EVERY, 0  # the search's recall is the bench's figure: test_search's
    yield cache
    recall.CACHE, recall.RECALL_EVERY = None, every


@pytest.fixture(scope="session")
def bikes_features(bikes, lite0, feature_cache) -> torch.Tensor:
    """(250, 320, 10, 10) features of every frame of bikes.mp4 at 320x320."""
    from services.encoder import FrameSource
    from services.encoder.extract import as_extractor
    ex = as_extractor(lite0, 320)
    frames = [f for _, f in FrameSource(bikes, 320)]  # decoded once: the cache's key and, on a miss, the encoding
    return feature_cache.encoded(ex, frames, lambda: torch.cat([ex(frames[i:i + 16])
                                                                for i in range(0, len(frames), 16)]))


def same_to_rounding(a: torch.Tensor, b: torch.Tensor, rel: float = 1e-4) -> bool:
    """Two memory states equal to float rounding, as a paper memory's log replayed in batches of writes is to the
    memory that stepped the same frames in turn (``MemoryNode._recover``)."""
    return a.shape == b.shape and float((a - b).abs().max()) <= rel * float(a.abs().max())


def run_ivm(*args: str) -> str:
    """``ivm ARGS`` in this process (the model is loaded once for all runs), without the caller's IVM_* settings;
    its stdout."""
    import contextlib
    import io

    from ivm.cli import main
    buf = io.StringIO()
    stray = {k: os.environ.pop(k) for k in [k for k in os.environ if k.startswith("IVM_")]}  # as clean_env() does
    threads = torch.get_num_threads()  # a benchmark sets its own: the next tests get the suite's back
    try:
        with contextlib.redirect_stdout(buf):
            rc = main(list(args))
    finally:
        os.environ.update(stray)
        torch.set_num_threads(threads)
    assert rc == 0, buf.getvalue()
    return buf.getvalue()


@pytest.fixture
def one_torch_thread():
    """Runs in this process on cores shared with other processes: one thread (two that spin took 20x longer)."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def ivm(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``ivm ARGS`` as a process without the caller's IVM_* settings; its completed process."""
    return subprocess.run([*IVM, *args], capture_output=True, text=True, timeout=timeout, env=clean_env())


def secure_config(tmp: Path, certs: Path | None, port: int, **changes) -> Path:
    """deploy/secure/local.yaml on a free port (certificates from ``certs``, else $IVM_CERTS)."""
    cfg = yaml.safe_load((ROOT / "deploy/secure/local.yaml").read_text())
    cfg["router"] = [f"tls/127.0.0.1:{port}"]
    cfg["zenoh"]["connect"] = [f"tls/127.0.0.1:{port}"]
    cfg["robot"] = f"sec{os.getpid()}"
    cfg["security"]["certs"] = str(certs) if certs else None
    cfg["security"]["boards"]["camfront"] = ["front"]  # a camera board that may publish camera front only
    cfg.update(changes)
    path = tmp / f"secure-{len(list(tmp.glob('secure-*')))}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("certs")
    make_certs(tmp / "ours", boards=["camfront"], passwords=True)
    make_certs(tmp / "theirs")  # the same identities, from another CA
    return {"ours": tmp / "ours", "theirs": tmp / "theirs"}


def in_ci() -> bool:
    """CI=true (``.ci/run`` sets it): every prerequisite of the suite is installed, none may be missing."""
    return os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def require(reason: str | None, what: str) -> None:
    """Nothing when ``reason`` is None; else skip with it (reported by ``-rs``), or fail under CI: a test that
    cannot run there is a set-up that broke, not a pass."""
    if reason is None:
        return
    if in_ci():
        pytest.fail(f"{what}: {reason} (CI=true: the set-up must provide it)")
    pytest.skip(f"{what}: {reason}")


def apt_install(package: str, present: Callable[[], bool]) -> None:
    """Install a Debian package where ``present()`` says it is missing (the test set-up of a fresh machine, as
    root); fails with apt's last words when it cannot."""
    import fcntl
    if present():
        return
    if os.geteuid() != 0 or not shutil.which("apt-get"):
        pytest.fail(f"{package} is missing: install it (apt-get install {package})")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    with open("/tmp/ivm-tests-apt.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the suite's workers in turn: apt takes one at a time
        if present():  # another worker installed it meanwhile
            return
        if subprocess.run(["apt-get", "install", "-y", package], env=env, capture_output=True).returncode:
            subprocess.run(["apt-get", "update"], env=env, capture_output=True)
            out = subprocess.run(["apt-get", "install", "-y", package], env=env, capture_output=True, text=True)
            assert out.returncode == 0, f"apt-get install {package} failed: {out.stderr[-500:]}"


@pytest.fixture(scope="session")
def chromium() -> Path:
    """Debian's chromium; installed with apt where missing (the test set-up of a fresh machine)."""
    apt_install("chromium", CHROMIUM.exists)
    return CHROMIUM


@pytest.fixture(scope="session")
def netns() -> None:
    """Network namespaces for the boards and fleet tests: iproute2 (``ip``, ``tc``) installed with apt where
    missing, as chromium is; then a probe namespace made and removed.  Skips with the reason where namespaces
    cannot be made (not root), fails under CI."""
    from ivm.boards import tool, unavailable
    if os.geteuid() == 0:
        apt_install("iproute2", lambda: bool(tool("ip") and tool("tc")))
    require(unavailable(), "network namespaces")


@pytest.fixture(scope="module")
def browser(chromium):
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        # evil.example and attacker.example resolve to loopback, as a DNS-rebinding attacker's names would
        b = p.chromium.launch(executable_path=str(chromium), args=[
            "--no-sandbox", "--host-resolver-rules=MAP evil.example 127.0.0.1, MAP attacker.example 127.0.0.1"])
        yield b
        b.close()


# ``make test-fast`` (the inner loop): the pure cores, without the tests that start ivm's processes, routers,
# browsers or namespaces, or replay long scenarios on real features.  CI and ``make test`` run everything.
SLOW_MODULES = {"test_boards", "test_cli", "test_fleet", "test_forged", "test_foxglove", "test_ros2", "test_security",
                "test_services", "test_web"}
SLOW_FIXTURES = {"bikes_features", "lite0_local", "drive", "browser", "netns", "certs"}
# module fixtures that stand up processes (10-37 s each): their tests run on one worker (``-n``), which sets one up
# once, where spread over two workers each set it up (measured: ~70 s of the suite's work twice over)
SHARED_SETUP = {"deployment", "streamed", "web", "plain_web", "foxglove_up", "bags"}


def pytest_collection_modifyitems(config, items) -> None:
    def module(it: pytest.Item) -> str:
        return it.module.__name__.rsplit(".", 1)[-1] if it.module else ""
    for item in items:
        fixtures = set(getattr(item, "fixturenames", ()))
        if module(item) in SLOW_MODULES or SLOW_FIXTURES & fixtures:
            item.add_marker(pytest.mark.slow)
        if "netns" in fixtures:  # run in turn on one worker (``-n``): the namespaces' addresses are fixed
            item.add_marker(pytest.mark.xdist_group("netns"))
        elif SHARED_SETUP & fixtures:
            item.add_marker(pytest.mark.xdist_group(module(item)))
