#!/usr/bin/env python3
"""Lines of Rust per crate (src/ only) and the longest functions of each.

usage: code_size.py [--top N] [CRATE_DIR ...]   (default: every crate of the workspace with a src/ folder)
Prints a Markdown table: crate, lines, files, the longest function with its length and file.
A function's length runs from its `fn` line to its closing brace.
"""
import os
import re
import sys

FN = re.compile(r"^\s*(?:pub(?:\([^)]*\))?\s+)?(?:const\s+)?(?:async\s+)?(?:unsafe\s+)?(?:extern\s+\"[^\"]*\"\s+)?fn\s+([A-Za-z_][A-Za-z0-9_]*)")


def functions(path):
    lines = open(path, encoding="utf-8").read().split("\n")
    out = []
    for i, line in enumerate(lines):
        m = FN.match(line)
        if not m:
            continue
        depth, opened = 0, False
        for j in range(i, len(lines)):
            code = re.sub(r"//.*", "", lines[j])
            code = re.sub(r"'(?:\\.|[^'\\])'", "", code)
            code = re.sub(r'"(?:\\.|[^"\\])*"', '""', code)
            if not opened and ";" in code and "{" not in code:
                break
            depth += code.count("{") - code.count("}")
            opened = opened or "{" in code
            if opened and depth <= 0:
                out.append((j - i + 1, m.group(1), path, i + 1))
                break
    return out


def main(argv):
    top = 1
    if argv[:1] == ["--top"]:
        top, argv = int(argv[1]), argv[2:]
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
    crates = argv or sorted(d for d in os.listdir(root) if os.path.isdir(os.path.join(root, d, "src")))
    print("| crate | lines | files | longest functions |")
    print("|---|---:|---:|---|")
    total = 0
    for c in crates:
        src = os.path.join(root, c, "src")
        files = [os.path.join(r, f) for r, _, fs in os.walk(src) for f in fs if f.endswith(".rs")]
        n = sum(open(f, encoding="utf-8").read().count("\n") for f in files)
        total += n
        fns = sorted((x for f in files for x in functions(f)), reverse=True)[:top]
        longest = "; ".join(f"`{name}` {length} ({os.path.relpath(p, src)}:{line})" for length, name, p, line in fns)
        print(f"| {os.path.basename(c)} | {n} | {len(files)} | {longest} |")
    print(f"| total | {total} | | |")


if __name__ == "__main__":
    main(sys.argv[1:])
