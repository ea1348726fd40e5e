"""Shared fixtures: the real nuScenes scene in ../shared, a prepared workspace of it and the
toy workspace (toyworld.py); the summary's list of skipped tests (see docs/testing.md).

Session fixtures are read, never written: each fails its teardown when a test changed it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import tiny


def _split_threads() -> None:
    """Under pytest-xdist (`-n N`), each worker's torch gets cores // N threads, before any test
    module imports torch, unless the user set OMP_NUM_THREADS: N workers × all cores each would
    oversubscribe the machine (OpenMP's spin-waits make that several times slower)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if workers > 1 and "OMP_NUM_THREADS" not in os.environ:
        threads = str(max(1, len(os.sched_getaffinity(0)) // workers))
        os.environ.update(OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)


_split_threads()

# Third-party packages pytest marks for assertion rewriting because they ship a pytest plugin:
# dash (open3d imports it; its plugin is off, `-p no:dash`) and hypothesis. Rewriting their
# ≈ 290 modules costs each worker ≈ 4 s of CPU whenever bytecode is not cached
# (PYTHONDONTWRITEBYTECODE), and their asserts are not ours to report.
UNREWRITTEN = ("dash", "hypothesis")


def pytest_configure(config):
    hook = getattr(config.pluginmanager, "rewrite_hook", None)
    marked = getattr(hook, "_must_rewrite", None)
    if isinstance(marked, set):  # pytest's marks (private; without them: rewritten, slower)
        marked.difference_update(UNREWRITTEN)


@pytest.fixture(autouse=True)
def _torch_threads_kept():
    """Each test leaves torch's thread count as it found it (a worker left at 2 threads beside
    another busy worker spins: the overfit test took 52.9 s of CPU after an in-process
    Trajectron++ training had set 2, 8.8 s at the worker's 1)."""
    torch = sys.modules.get("torch")
    before = torch.get_num_threads() if torch is not None else None
    yield
    torch = sys.modules.get("torch")
    if torch is not None and before is not None and torch.get_num_threads() != before:
        torch.set_num_threads(before)


REAL_ROOT = Path(__file__).resolve().parents[2] / "shared" / "nuscenes-real"
REAL_VERSION = "v1.0-mini"


def _require_real() -> Path:
    if not (REAL_ROOT / REAL_VERSION / "scene.json").exists():
        pytest.skip(f"real nuScenes scene not found at {REAL_ROOT} (../shared is absent)")
    return REAL_ROOT


@pytest.fixture(scope="session")
def real_root() -> Path:
    return _require_real()


@pytest.fixture(scope="session")
def real_nusc(real_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=REAL_VERSION, dataroot=str(real_root), verbose=False)


@pytest.fixture(scope="session")
def real_workspace(real_root, tmp_path_factory) -> Path:
    """The real scene prepared with keyframes only (it ships no sweep files)."""
    from pipeline.prepare import prepare_workspace

    out = tmp_path_factory.mktemp("real_ws")
    prepare_workspace(real_root, REAL_VERSION, out, nsweeps=1, progress=False)
    with tiny.unchanged(out, "real_workspace"):
        yield out


@pytest.fixture(scope="session")
def toy(tmp_path_factory) -> Path:
    """The toy world of `tiny.TOY` (4 frames, 3 cars, 1 pedestrian), shared by every module
    that only reads it; a test that writes into a workspace makes its own."""
    from toyworld import make_toy_workspace

    root = make_toy_workspace(tmp_path_factory.mktemp("toy"), **tiny.TOY)
    with tiny.unchanged(root, "toy workspace"):
        yield root


# --- skips are loud: each is a guarantee not checked on this machine -------------------------

def pytest_terminal_summary(terminalreporter, exitstatus, config):
    _module_report(terminalreporter, config)
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped:
        return
    tr = terminalreporter
    tr.section(f"{len(skipped)} test(s) SKIPPED: what they check was NOT checked here",
               sep="!", red=True, bold=True)
    for rep in skipped:
        reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else str(rep.longrepr)
        tr.line(f"SKIPPED {rep.nodeid}: {reason.removeprefix('Skipped: ')}", red=True)
    if _no_skip():
        tr.line("FD_TEST_NO_SKIP=1: the run fails because of these skips", red=True, bold=True)


def _no_skip() -> bool:
    import os

    return os.environ.get("FD_TEST_NO_SKIP", "") not in ("", "0")


# --- the fast tier covers every module --------------------------------------------------------

PACKAGES = ("pipeline", "baselines", "futuredet", "trajectron", "reports", "fd")


def _fd_modules() -> list[str]:
    root = Path(__file__).resolve().parents[1]
    names = []
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            parts = p.relative_to(root).with_suffix("").parts
            names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


_IMPORTED: set[str] = set()  # the controller's union of its xdist workers' fd modules


def _imported_fd_modules() -> list[str]:
    import sys

    return [m for m in _fd_modules() if m in sys.modules]


def pytest_sessionfinish(session, exitstatus):
    """A worker (pytest-xdist) sends the fd modules it imported to the controller; FD_TEST_NO_SKIP=1
    (e.g. in CI where the machine can mount): a skip fails the run."""
    if hasattr(session.config, "workeroutput"):
        session.config.workeroutput["fd_modules"] = _imported_fd_modules()
        return
    rep = session.config.pluginmanager.get_plugin("terminalreporter")
    if _no_skip() and rep is not None and rep.stats.get("skipped") and exitstatus == 0:
        session.exitstatus = 1


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    _IMPORTED.update(getattr(node, "workeroutput", {}).get("fd_modules", ()))


def _module_report(terminalreporter, config) -> None:
    """With `-m "not slow"`: which of fd's modules no test process imported (a module no
    fast test reaches); the tier's promise is none."""
    if "not slow" not in (config.getoption("markexpr") or ""):
        return
    if not terminalreporter.stats.get("passed"):
        return
    mods = _fd_modules()
    seen = _IMPORTED | set(_imported_fd_modules())
    missing = [m for m in mods if m not in seen]
    tr = terminalreporter
    tr.section("fast tier: fd modules reached", sep="-")
    tr.line(f"{len(mods) - len(missing)} of {len(mods)} fd modules imported by the fast tier"
            + (f"; NOT reached: {', '.join(missing)}" if missing else ""),
            red=bool(missing), green=not missing)


# --- FD_TEST_CPU=FILE: each test's CPU seconds (this process + its children), load-independent

@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    path = os.environ.get("FD_TEST_CPU")
    if not path:
        yield
        return
    import resource
    import time

    def cpu():
        s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime

    (s0, c0), w0, t0 = cpu(), time.monotonic(), time.time()
    yield
    (s1, c1), w1 = cpu(), time.monotonic()
    worker = os.environ.get("PYTEST_XDIST_WORKER", "-")  # with the start: a timeline per worker
    with open(path, "a") as fh:
        fh.write(f"{item.nodeid}\t{s1 - s0:.2f}\t{c1 - c0:.2f}\t{w1 - w0:.2f}\t{worker}"
                 f"\t{t0:.2f}\n")


# --- slow tests of files other sessions own, marked here (their owners may move the marks in
# place): tests that build a whole demo or experiment grid, and the node ids in SLOW

SLOW_FIXTURES = {"tests/test_demo.py": {"demo"}, "tests/test_experiment.py": {"grid"}}
# (test_bootstrap.py's enumerated distributions: 3 s CPU each, FD_TEST_CPU)
SLOW: tuple[str, ...] = (
    "tests/test_demo.py::test_rerun_reuses_every_stage",
    "tests/test_demo.py::test_demo_keys_follow_every_setting_but_workers",
    "tests/test_bootstrap.py::test_interval_matches_the_enumerated_bootstrap_distribution",
)


# --- pytest-xdist (`-n 2 --dist loadgroup`, docs/testing.md): tests that share a module-scoped
# fixture run on one worker (built once, not once per worker); the two files that start a
# Slurm cluster share one worker, so two clusters never start at once on one machine

SLURM_FILES = ("tests/test_executors_slurm.py", "tests/test_experiment_executors.py")
# the longest chains first (scheduled first, so the many short tests fill the other workers
# meanwhile instead of a long chain starting last): the README walkthrough (≈ 170 s on its own),
# the Slurm group (mostly waiting on the scheduler), the demo's module fixture
FIRST = ("tests/test_docs.py::test_readme_walkthrough_runs_as_written", *SLURM_FILES,
         "tests/test_demo.py")


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core, and one more (PYTEST_XDIST_AUTO_NUM_WORKERS overrides):
    the Slurm group's worker mostly waits on the scheduler and its jobs, the real-time limit
    of one among them (≈ 1.5 min); the extra worker keeps the cores busy meanwhile."""
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None
    return len(os.sched_getaffinity(0)) + 1


def _group(item) -> str | None:
    path = item.nodeid.split("::", 1)[0]
    if path in SLURM_FILES:
        return "slurm"
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs.values() if info is not None else ()
    return path if any(d and d[-1].scope == "module" for d in defs) else None


def pytest_collection_modifyitems(config, items):
    for item in items:
        path = item.nodeid.split("::", 1)[0]
        uses = set(getattr(item, "fixturenames", ()))
        if item.nodeid.startswith(SLOW) or uses & SLOW_FIXTURES.get(path, set()):
            item.add_marker(pytest.mark.slow)
        group = _group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
    if os.environ.get("PYTEST_XDIST_WORKER"):  # every worker sorts alike; one process keeps the order
        items.sort(key=lambda it: next((i for i, f in enumerate(FIRST)
                                        if it.nodeid.startswith(f)), len(FIRST)))
