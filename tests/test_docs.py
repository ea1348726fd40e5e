"""The documentation cannot drift: the README's walkthrough runs as written, docs/cli.md is the
CLI's own reference, the README stays short and its links resolve."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def walkthrough(readme: str) -> list[str]:
    """The command lines of the first ```bash block under `## Walkthrough` (comments and blank
    lines dropped; the lines themselves unchanged)."""
    section = readme.split("\n## Walkthrough", 1)[1].split("\n## ", 1)[0]
    block = section.split("```bash\n", 1)[1].split("\n```", 1)[0]
    return [ln for ln in block.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


def timed_script(lines: list[str]) -> str:
    """One bash script running `lines` in order (shared shell state: `source`, variables),
    stopping at the first failure and printing `WALL <seconds> <line>` after each."""
    out = ["set -euo pipefail"]
    for ln in lines:
        out += ["_t=$(date +%s.%N)", ln,
                f'echo "WALL $(awk "BEGIN {{print $(date +%s.%N) - $_t}}") "{shlex.quote(ln)} >&2']
    return "\n".join(out) + "\n"


def run_walkthrough(cwd: Path, lines: list[str], timeout: int = 3600
                    ) -> tuple[subprocess.CompletedProcess, list[tuple[float, str]]]:
    """Run the walkthrough in `cwd` as a fresh clone would: `.venv` and `experiments/` of this
    checkout linked there, fd imported from this checkout."""
    cwd.mkdir(parents=True, exist_ok=True)
    for name in (".venv", "experiments"):
        if not (cwd / name).exists():
            (cwd / name).symlink_to(ROOT / name)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(["bash", "-c", timed_script(lines)], cwd=cwd, env=env, text=True,
                          check=False, capture_output=True, timeout=timeout)
    walls = [(float(m.group(1)), m.group(2)) for m in
             re.finditer(r"^WALL ([\d.]+) (.*)$", proc.stderr, re.MULTILINE)]
    return proc, walls


def test_readme_is_short_and_its_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text)
    assert len(links) >= 10
    missing = [ln for ln in links if not ln.startswith("http") and not (ROOT / ln).exists()]
    assert missing == []


def test_walkthrough_covers_the_flow():
    lines = walkthrough(README.read_text())
    text = "\n".join(lines)
    assert lines[0].startswith("source .venv/bin/activate")
    for step in ("fd synth", "fd prepare", "fd detect --simulated", "fd run-baselines",
                 "fd evaluate", "fd report --table breakdown", "--config detector",
                 "--config futuredet", "--config faf", "fd track", "--config trajectron",
                 "--tracks", "fd report --table results", "--plot bev", "fd experiment run",
                 "fd experiment status"):
        assert step in text, step


@pytest.mark.slow
def test_readme_walkthrough_runs_as_written(tmp_path):
    """Every command of the README's walkthrough, as written, in a fresh folder (≈ 2 min on
    2 idle cores, docs/results/walkthrough.md; its world is 4 scenes × 10 s and every training
    stops at --max-steps)."""
    proc, walls = run_walkthrough(tmp_path, walkthrough(README.read_text()))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert len(walls) == len(walkthrough(README.read_text()))
    ws = tmp_path / "ws" / "walk"
    for f in ("predictions/simdet-baselines.parquet", "detections/detector.parquet",
              "predictions/detector-baselines.parquet", "predictions/futuredet.parquet",
              "predictions/faf.parquet", "tracks/detector-track.parquet",
              "predictions/detector-track+trajectron.parquet", "eval/metrics.parquet"):
        assert (ws / f).is_file(), f
    assert (tmp_path / "ws" / "walk-table2" / "report.md").is_file()
    assert "| futuredet" in proc.stdout and "Traceback" not in proc.stderr


def test_cli_reference_is_generated_from_the_cli():
    from fd.reference import DOC, cli_reference

    text = cli_reference()
    assert DOC.read_text() == text, "docs/cli.md is out of date: run `python -m fd.reference`"
    for cmd in ("fd synth", "fd train", "fd experiment run", "fd experiment status"):
        assert f"## `{cmd}`" in text
    assert "| `--dry-run`" in text and "| `--min-score`" in text


def test_commands_page_names_every_inference_key():
    """docs/commands.md lists `fd infer --set`'s keys: the code's INFERENCE_KEYS, no more, no
    fewer (the README once listed 5 in one place and 7 in another)."""
    from futuredet.config import INFERENCE_KEYS

    text = (ROOT / "docs" / "commands.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("Inference keys"))
    assert re.findall(r"`([\w.*]+)`", line.split("): ", 1)[1]) == list(INFERENCE_KEYS)


if __name__ == "__main__":  # time the walkthrough: python tests/test_docs.py OUT_DIR
    t0 = time.perf_counter()
    proc, walls = run_walkthrough(Path(sys.argv[1]), walkthrough(README.read_text()))
    for wall, line in walls:
        print(f"{wall:8.1f} s  {line}")
    print(f"total {time.perf_counter() - t0:.0f} s, exit {proc.returncode}")
    if proc.returncode:
        print(proc.stderr[-4000:])
