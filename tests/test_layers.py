"""The layering rules of scripts/import_graph.py hold: imports run one way, down; no cycle."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_imports_run_one_way_and_have_no_cycle():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py"), "--check"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "rules: all hold" in proc.stdout


def test_checker_sees_an_upward_import_and_a_cycle(tmp_path):
    """The checker itself can fail: a planted upward import and a cycle are both reported."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" / "import_graph.py")
    ig = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ig)
    graph = {"pipeline.io": {"futuredet.model"}, "futuredet.model": {"futuredet.data"},
             "futuredet.data": {"futuredet.model"}, "reports.render": {"pipeline.prepare"},
             "pipeline.schemas": {"pipeline.evaluate"}}
    bad = ig.violations(graph)
    assert "pipeline.io imports futuredet.model" in bad
    assert "reports.render imports pipeline.prepare (reports may import only the ground)" in bad
    assert "import cycle: futuredet.data ↔ futuredet.model" in bad
    assert "pipeline.schemas imports pipeline.evaluate (the ground may import only the ground)" in bad
    assert len(bad) == 4


_LOADED = """
import sys
from fd.cli import main
print("BEFORE", sorted(m for m in sys.modules if m.startswith("fd.commands.")),
      "torch" in sys.modules)
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print("AFTER", sorted(m for m in sys.modules if m.startswith("fd.commands.")),
      "torch" in sys.modules, "duckdb" in sys.modules, "fd.experiment" in sys.modules)
"""


def test_a_command_loads_only_its_own_module():
    """`fd query --help` in a fresh process: fd.cli alone imports no command module; the
    command imports its own (fd.commands.results: DuckDB), not torch's or the experiment's."""
    proc = subprocess.run([sys.executable, "-c", _LOADED, "query", "--help"],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    lines = {ln.split(" ", 1)[0]: ln.split(" ", 1)[1] for ln in proc.stdout.splitlines()
             if ln.startswith(("BEFORE ", "AFTER "))}
    assert lines["BEFORE"] == "[] False"
    assert lines["AFTER"] == "['fd.commands.results'] False True False"
