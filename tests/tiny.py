"""The tiny settings the tests train and infer with, defined once (issue 34; they were pasted
into eight test files).

`MODEL`: a 25.6 m square at 0.2 m pillars with one-block, 16/32-channel stages, the smallest
model that still learns the toy world's cars (`test_model_train.py::test_overfit_reaches_ap_det`).
`TOY`: the toy world most CLI and training tests share (toyworld.make_toy_workspace keywords).
`NO_CACHE`: a test that trains or infers on a fixture shared with other tests keeps the point
cache out of it (the cache writes into the workspace: `W/.fd-cache/points/`).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from contextlib import contextmanager
from pathlib import Path

MODEL = ("x_min_m=-12.8", "x_max_m=12.8", "y_min_m=-12.8", "y_max_m=12.8", "pillar_m=0.2",
         "pfn_channels=16", "layer_nums=1,1", "layer_strides=1,2", "layer_channels=16,32",
         "up_channels=32,32", "out_stride=1", "head_channels=32", "head_conv_channels=16")
TOY = {"frames": 4, "nsweeps": 2, "cars": 3, "pedestrians": 1, "extent_m": 8,
       "car_speed_max_mps": 2.0}
NO_CACHE = "data.point_cache=false"


def overrides(*extra: str) -> list[str]:
    """MODEL then `extra` (later keys win), as `apply_overrides` / `--set` take them."""
    return [*MODEL, *extra]


def sets(items) -> list[str]:
    """`--set k=v` pairs for the CLI."""
    return [a for s in items for a in ("--set", s)]


def config(method=None, *extra: str):
    """The tiny model's config for `method` (default: the detector)."""
    from futuredet.config import Method, apply_overrides, make_config

    return apply_overrides(make_config(method or Method.DETECTOR), overrides(*extra))


# provenance a stage appends to a workspace it reads (fd infer records its method there):
# not the fixture's data, so not part of its digest
PROVENANCE = ("methods", "method_settings")


def tree_digest(root: Path) -> str:
    """sha256 over every relative path and file's bytes under `root` (PROVENANCE aside)."""
    h = hashlib.sha256()
    for dirpath, dirnames, filenames in os.walk(root):
        if Path(dirpath) == Path(root):
            dirnames[:] = [d for d in dirnames if d not in PROVENANCE]
        dirnames.sort()
        for name in sorted(filenames):
            p = os.path.join(dirpath, name)
            h.update(os.path.relpath(p, root).encode() + b"\0")
            with open(p, "rb") as fh:
                h.update(hashlib.sha256(fh.read()).digest())
        for name in dirnames:
            h.update(os.path.relpath(os.path.join(dirpath, name), root).encode() + b"/\0")
    return h.hexdigest()


@contextmanager
def unchanged(root: Path, what: str):
    """For a shared fixture's lifetime: fail its teardown when a test wrote into `root`."""
    before = tree_digest(root)
    yield
    cache = Path(root) / ".fd-cache"
    assert not cache.exists(), f"a test wrote the point cache into the shared {what} ({cache})"
    assert tree_digest(root) == before, f"a test wrote into the shared {what} {root}"


def run_main(capfd, *args) -> subprocess.CompletedProcess:
    """`fd ARGS` through `fd.cli.main` in this process (no interpreter start-up): the exit
    code and stdout / stderr captured at the file descriptors, as a subprocess's would be.
    For bad input and faults a fresh process adds nothing to; kill -9, Ctrl-C and umask
    cases run a subprocess."""
    from fd.cli import main

    capfd.readouterr()
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    out, err = capfd.readouterr()
    return subprocess.CompletedProcess([str(a) for a in args], code, out, err)


_READY = ("import pathlib, sys\nfrom fd.cli import main\npathlib.Path(sys.argv[1]).touch()\n"
          "main(sys.argv[2:])\n")


def start_when_ready(marker: Path, *args, timeout: float = 120) -> subprocess.Popen:
    """Start `fd ARGS` in a subprocess and return once it has imported fd and entered
    `main` (it touches `marker` first): a signal sent now lands in the command, not in the
    interpreter's start-up, however loaded the machine is."""
    import sys
    import time

    marker = Path(marker)
    proc = subprocess.Popen([sys.executable, "-c", _READY, str(marker), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not marker.exists():
        if proc.poll() is not None or time.monotonic() - t0 > timeout:
            proc.kill()
            _, err = proc.communicate()
            raise AssertionError(f"fd {args[0]} never started: {err[-2000:]}")
        time.sleep(0.02)
    return proc


def exit_code(argv) -> int:
    """`fd ARGV` in-process (output left to pytest's capture): its exit code (0 when `main`
    returns)."""
    from fd.cli import main

    try:
        main([str(a) for a in argv])
    except SystemExit as exc:
        return int(exc.code or 0)
    return 0


def code_and_err(capsys, *args) -> tuple[int, str]:
    """`fd ARGS` in-process, which must exit (SystemExit): (exit code, captured stderr)."""
    import pytest

    from fd.cli import main

    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    return exc.value.code, capsys.readouterr().err


def files(root: Path) -> dict[str, bytes]:
    """Every file under `root`: relative path → bytes (to assert nothing was written)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(Path(root).rglob("*"))
            if p.is_file()}


def experiment_world(root: Path, toml_text: str, name: str = "grid.toml") -> tuple[Path, Path]:
    """The toy world of `TOY` at root/toy and an experiment TOML root/`name` holding
    `toml_text`: (workspace, toml)."""
    from toyworld import make_toy_workspace

    ws = make_toy_workspace(Path(root) / "toy", **TOY)
    toml = Path(root) / name
    toml.write_text(toml_text)
    return ws, toml


def main_ok(*args) -> None:
    """`fd ARGS` in-process for a fixture (output left to pytest's capture); fails unless the
    command exits 0."""
    from fd.cli import main

    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        assert exc.code in (0, None), f"fd {' '.join(map(str, args))} exited {exc.code}"
