"""Compare the programs that processes compiled, from a `$REFHIL_PROGRAM_DUMP` directory
(`refhil_jax.train.dump_program`): why did a persistent compilation cache miss?

    REFHIL_PROGRAM_DUMP=gpu_runs/programs python -m experiments.sweep ... --group       # fresh
    REFHIL_PROGRAM_DUMP=gpu_runs/programs python -m experiments.sweep ... --resume      # resumed
    python -m benchmarks.program_diff gpu_runs/programs

Prints, per module name (`jit__lambda`, `jit_init_run`, ...), one row per compile: process,
argument signature, StableHLO hash and size, compile seconds (a cache load takes seconds, a
GPU compile of a chunk minutes). For a module compiled with one signature but different texts
it prints the unified diff of the two latest texts (the change that made the key differ); the
same text compiled at length twice means the key differed outside the text (compile options,
XLA flags, jaxlib, devices).
"""
from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
from collections import defaultdict


def read_records(directory):
    path = os.path.join(directory, "programs.jsonl")
    if not os.path.exists(path):
        raise SystemExit(f"error: no {path} (was REFHIL_PROGRAM_DUMP set to {directory}?)")
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


def text_of(directory, rec):
    with open(os.path.join(directory, f"{rec['module']}-{rec['ir_sha256'][:16]}.mlir")) as fh:
        return fh.read().splitlines()


def fenced_diff(a, b, from_name: str, to_name: str, max_lines: int):
    """(number of lines of the unified diff of line lists `a` -> `b`, its first `max_lines`
    lines, each cut at 300 characters, fenced as Markdown code)."""
    diff = list(difflib.unified_diff(a, b, from_name, to_name, n=1, lineterm=""))
    return len(diff), ["```"] + [line[:300] for line in diff[:max_lines]] + ["```"]


def report(directory, max_diff_lines: int = 200) -> str:
    """The table and diffs as Markdown."""
    recs = read_records(directory)
    by_module = defaultdict(list)
    for r in recs:
        by_module[r["module"]].append(r)
    out = [f"## programs in {directory}: {len(recs)} compiles, {len(by_module)} module names", ""]
    for module, rs in sorted(by_module.items()):
        out += [f"### {module}", "", "| pid | signature | StableHLO sha256 | bytes | compile s |",
                "|---|---|---|---:|---:|"]
        out += [f"| {r['pid']} | {r['signature_sha256'][:12]} | {r['ir_sha256'][:16]} | "
                f"{r['ir_bytes']} | {r['compile_s']:.1f} |" for r in rs]
        by_sig = defaultdict(list)
        for r in rs:
            by_sig[r["signature_sha256"]].append(r)
        for sig, srs in by_sig.items():
            texts = list(dict.fromkeys(r["ir_sha256"] for r in srs))   # first-seen order
            if len(texts) > 1:
                a, b = [next(r for r in srs if r["ir_sha256"] == h) for h in texts[-2:]]
                n, block = fenced_diff(text_of(directory, a), text_of(directory, b),
                                       f"{a['ir_sha256'][:16]} (pid {a['pid']})",
                                       f"{b['ir_sha256'][:16]} (pid {b['pid']})",
                                       max_diff_lines)
                out += ["", f"signature {sig[:12]}: {len(texts)} different texts; diff of the "
                        f"latest two ({n} lines, the first {max_diff_lines}):"] + block
            elif len(srs) > 1:
                out += ["", f"signature {sig[:12]}: one text in {len(srs)} compiles "
                        f"(long compile times for each mean the cache key differed outside "
                        f"the text)"]
        out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("directory", help="the $REFHIL_PROGRAM_DUMP directory")
    ap.add_argument("--max-diff-lines", type=int, default=200)
    args = ap.parse_args(argv)
    print(report(args.directory, args.max_diff_lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
