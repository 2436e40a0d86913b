#!/usr/bin/env python3
"""Find import circles between the modules of each crate.

A module is a source file (`a/b.rs` or `a/b/mod.rs` is module `a::b`). Module A depends on module B when A
names B, or an item of B, through `crate::` or `super::`/`self::` in a `use` statement or an inline path. A
module's references to its own descendants are its interior and do not count. Every strongly connected set
of two or more modules is printed; the exit status is 1 when there is one.

usage: import_cycles.py [CRATE_DIR ...]   (default: every crate of the workspace with a src/ folder)
"""
import os
import re
import sys

USE = re.compile(r"\buse\s+((?:crate|super|self)\b[^;]*);", re.S)
INLINE = re.compile(r"\b((?:crate|super)(?:::(?:super|[A-Za-z_][A-Za-z0-9_]*))+)")


def modules(src):
    mods = {}
    for root, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(root, f), src)
            parts = rel[:-3].split(os.sep)
            if parts[-1] in ("mod", "lib", "main"):
                parts = parts[:-1]
            if parts and parts[0] == "bin":
                continue
            mods[tuple(parts)] = os.path.join(root, f)
    return mods


def expand(path):
    """`crate::{a::b, c::{d, e}}` -> [crate::a::b, crate::c::d, crate::c::e]."""
    path = re.sub(r"\s+", "", path)
    i = path.find("{")
    if i < 0:
        return [path.split(" as ")[0]]
    head, depth, items, start = path[:i], 0, [], i + 1
    for j in range(i, len(path)):
        c = path[j]
        if c == "{":
            depth += 1
        elif c == "}":
            depth -= 1
            if depth == 0:
                items.append(path[start:j])
                break
        elif c == "," and depth == 1:
            items.append(path[start:j])
            start = j + 1
    out = []
    for it in items:
        if it:
            out += expand(head + it) if it != "self" else [head.rstrip(":")]
    return out


def strip(text):
    text = re.sub(r"//[^\n]*", "", text)
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r'"(?:\\.|[^"\\])*"', '""', text)


def resolve(path, here, mods):
    segs = path.split("::")
    if segs[0] == "crate":
        base, segs = [], segs[1:]
    else:
        base = list(here)
        while segs and segs[0] in ("super", "self"):
            if segs[0] == "super":
                base = base[:-1]
            segs = segs[1:]
    full = base + [s for s in segs if s != "*"]
    for n in range(len(full), -1, -1):
        if tuple(full[:n]) in mods:
            return tuple(full[:n])
    return None


def graph(src):
    mods = modules(src)
    edges = {m: set() for m in mods}
    for m, f in mods.items():
        text = strip(open(f, encoding="utf-8").read())
        paths = [p for u in USE.findall(text) for p in expand(u)]
        paths += [p for p in INLINE.findall(USE.sub("", text))]
        for p in paths:
            t = resolve(p, m, mods)
            if t is None or t == m or t[: len(m)] == m:
                continue
            edges[m].add(t)
    return edges


def circles(edges):
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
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

    sys.setrecursionlimit(10000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def name(m):
    return "::".join(m) or "crate"


def main(argv):
    here = os.path.dirname(os.path.abspath(__file__))
    crates = argv or sorted(
        os.path.join(here, "..", d)
        for d in os.listdir(os.path.join(here, ".."))
        if os.path.isdir(os.path.join(here, "..", d, "src"))
    )
    bad = 0
    for c in crates:
        edges = graph(os.path.join(c, "src"))
        for comp in circles(edges):
            bad += 1
            inner = [f"{name(a)} -> {name(b)}" for a in comp for b in sorted(edges[a]) if b in comp]
            print(f"{os.path.basename(os.path.normpath(c))}: circle of {len(comp)}: " + ", ".join(inner))
    if bad:
        print(f"{bad} import circle(s)")
        return 1
    print(f"no import circles in {len(crates)} crate(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
