"""The package's internal import graph, from the AST (nothing is imported or run).

    python lab/import_graph.py [--src src/drnwm] [--verbose]

Prints:
- internal imports: every `import drnwm...` / `from drnwm... import` / relative import statement
  target, counted once per (file, target module) pair; how many of them sit inside a function;
- lines of src: physical lines of every .py file below --src;
- module circles: strongly connected components (size > 1) of the module graph (a package's
  `__init__` is a module; `from drnwm.a import b` names module a.b when a/b.py exists, else a);
- package circles and upward imports: the graph between the packages right below drnwm (a file
  directly in drnwm/ is its own package), its circles, and the edges that point back up: the fewest
  import statements whose removal leaves the package graph acyclic (greedy: the weakest edge of a
  remaining circle first); `floors` is the longest dependency chain of the graph without them.
"""

from __future__ import annotations

import argparse
import ast
from collections import defaultdict
from pathlib import Path


def module_name(path: Path, src: Path) -> str:
    rel = path.relative_to(src.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def resolve(base: str, name: str | None, level: int, current: str, is_pkg: bool) -> str:
    if level == 0:
        return name or ""
    parts = current.split(".")
    if not is_pkg:
        parts = parts[:-1]
    parts = parts[: len(parts) - (level - 1)] if level > 1 else parts
    return ".".join(parts + ([name] if name else []))


def collect(src: Path):
    modules = {module_name(p, src): p for p in sorted(src.rglob("*.py"))}
    root = src.name
    edges: dict[tuple[str, str], bool] = {}  # (from, to) -> True if at least one import is top-level
    lines = 0
    for mod, path in modules.items():
        text = path.read_text()
        lines += len(text.splitlines())
        tree = ast.parse(text)
        is_pkg = path.name == "__init__.py"
        parents = {}
        for node in ast.walk(tree):
            for child in ast.iter_child_nodes(node):
                parents[child] = node

        def in_function(node) -> bool:
            while node in parents:
                node = parents[node]
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                    return True
            return False

        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = resolve("", node.module, node.level, mod, is_pkg)
                for a in node.names:
                    sub = f"{base}.{a.name}"
                    targets.append(sub if sub in modules else base)
            for t in targets:
                if not (t == root or t.startswith(root + ".")):
                    continue
                while t not in modules and "." in t:
                    t = t.rsplit(".", 1)[0]
                if t == mod:
                    continue
                top = not in_function(node)
                edges[(mod, t)] = edges.get((mod, t), False) or top
    return modules, edges, lines


def sccs(nodes, adj):
    """Tarjan's strongly connected components."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in adj.get(v, ()):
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
            out.append(sorted(comp))

    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def package_of(mod: str) -> str:
    parts = mod.split(".")
    return ".".join(parts[:2]) if len(parts) > 1 else mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--src", default=str(Path(__file__).resolve().parents[1] / "src" / "drnwm"))
    ap.add_argument("--verbose", action="store_true")
    a = ap.parse_args()
    src = Path(a.src).resolve()
    modules, edges, lines = collect(src)
    nested = sum(1 for top in edges.values() if not top)
    print(f"lines of src: {lines} in {len(modules)} files")
    print(f"internal imports: {len(edges)} (file, module) pairs, {nested} only inside functions")

    adj = defaultdict(set)
    for (s, t) in edges:
        adj[s].add(t)
    circles = [c for c in sccs(modules, adj) if len(c) > 1]
    print(f"module circles: {len(circles)}")
    for c in circles:
        print("  " + " <-> ".join(c))

    pkg_edges: dict[tuple[str, str], list[tuple[str, str]]] = defaultdict(list)
    for (s, t) in edges:
        ps, pt = package_of(s), package_of(t)
        if ps != pt and pt != src.name:
            pkg_edges[(ps, pt)].append((s, t))
    packages = {package_of(m) for m in modules} - {src.name}
    padj = defaultdict(set)
    for (s, t) in pkg_edges:
        padj[s].add(t)
    pcircles = [c for c in sccs(packages, padj) if len(c) > 1]
    print(f"package circles: {len(pcircles)}")
    for c in pcircles:
        print("  " + " <-> ".join(c))
    upward = []
    remaining = dict(pkg_edges)
    while True:
        radj = defaultdict(set)
        for (s, t) in remaining:
            radj[s].add(t)
        comps = [set(c) for c in sccs(packages, radj) if len(c) > 1]
        if not comps:
            break
        inside = [(e, len(v)) for e, v in remaining.items() if any(e[0] in c and e[1] in c for c in comps)]
        weakest = min(inside, key=lambda ev: (ev[1], ev[0]))[0]
        upward.append((weakest, remaining.pop(weakest)))
    n_up = sum(len(v) for _, v in upward)
    print(f"upward imports between packages: {n_up}")
    for (s, t), v in upward:
        for f, m in v:
            print(f"  {s} -> {t}: {f} imports {m}")
    depth: dict[str, int] = {}

    def floor(p, seen=()):
        if p not in depth:
            below = [t for (s, t) in remaining if s == p and t not in seen]
            depth[p] = 1 + max((floor(t, seen + (p,)) for t in below), default=0)
        return depth[p]

    print(f"floors: {max(floor(p) for p in packages)}")
    if a.verbose:
        for p in sorted(packages, key=lambda p: (floor(p), p)):
            deps = sorted(t for (s, t) in remaining if s == p)
            print(f"  floor {floor(p):2d} {p}: {', '.join(deps)}")


if __name__ == "__main__":
    main()
