"""Print fd's import graph by package and check its layering rules.

    python scripts/import_graph.py            # edges by package, the largest modules
    python scripts/import_graph.py --check    # also exit 1 on a broken rule

Rules (imports anywhere in a module, at module level or inside a function):
- `pipeline` (ground and stages) imports none of `baselines`, `futuredet`, `trajectron`,
  `reports`, `fd`;
- the ground (`pipeline.{errors, io, geometry, schemas, classes, workspace, settings,
  keyframes}`)
  imports only the ground; `reports` imports only the ground;
- the methods import neither `reports` nor `fd`; `baselines` and `futuredet` import no other
  method, `trajectron` only `baselines` (the tracks table);
- no import cycle between modules.
Reads the source with `ast`; imports nothing of fd.
"""

from __future__ import annotations

import argparse
import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "baselines", "futuredet", "trajectron", "reports", "fd")
GROUND = {"pipeline", "pipeline.errors", "pipeline.io", "pipeline.geometry", "pipeline.schemas",
          "pipeline.classes",
          "pipeline.workspace", "pipeline.settings", "pipeline.keyframes"}
FORBIDDEN = {"pipeline": {"baselines", "futuredet", "trajectron", "reports", "fd"},
             "reports": {"baselines", "futuredet", "trajectron", "fd"},
             "baselines": {"futuredet", "trajectron", "reports", "fd"},
             "futuredet": {"baselines", "trajectron", "reports", "fd"},
             "trajectron": {"futuredet", "reports", "fd"}}  # it forecasts baselines' tracks


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """fd modules that `name` imports (the longest known prefix of each imported name)."""
    out = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".")[: len(name.split(".")) - node.level + is_pkg]
                base = ".".join(anchor + ([base] if base else []))
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            parts = t.split(".")
            for i in range(len(parts), 0, -1):
                cand = ".".join(parts[:i])
                if cand in known and cand != name:
                    out.add(cand)
                    break
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def violations(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for src, targets in sorted(graph.items()):
        pkg = src.split(".")[0]
        for t in sorted(targets):
            if t.split(".")[0] in FORBIDDEN.get(pkg, ()):
                bad.append(f"{src} imports {t}")
            elif pkg == "reports" and t.startswith("pipeline") and t not in GROUND:
                bad.append(f"{src} imports {t} (reports may import only the ground)")
            elif src in GROUND and t not in GROUND:
                bad.append(f"{src} imports {t} (the ground may import only the ground)")
    bad += ["import cycle: " + " ↔ ".join(c) for c in cycles(graph)]
    return bad


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a rule is broken")
    args = ap.parse_args()
    mods = modules()
    graph = {m: imports_of(m, p, set(mods)) for m, p in mods.items()}
    edges: dict[tuple[str, str], int] = {}
    for src, targets in graph.items():
        for t in targets:
            key = (src.split(".")[0], t.split(".")[0])
            if key[0] != key[1]:
                edges[key] = edges.get(key, 0) + 1
    print("imports by package (module-level and in functions; count of module pairs):")
    for (a, b), n in sorted(edges.items()):
        print(f"  {a:10s} → {b:10s} {n}")
    sizes = sorted(((len(p.read_text().splitlines()), m) for m, p in mods.items()), reverse=True)
    print("largest modules (lines):")
    for n, m in sizes[:5]:
        print(f"  {n:5d} {m}")
    bad = violations(graph)
    print("rules: " + ("all hold" if not bad else f"{len(bad)} broken"))
    for b in bad:
        print("  " + b)
    return 1 if bad and args.check else 0


if __name__ == "__main__":
    sys.exit(main())
