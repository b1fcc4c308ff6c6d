"""Static cost of one compiled `Agent.update` per variant: XLA ops, FLOPs and bytes accessed.

    python -m benchmarks.update_cost --variants refhil,hil_serl,hg_dagger

Compiles `jax.jit(agent.update)` on the default backend at the learner_throughput sizes
(batch 256 per buffer x 6 buffers, K = 200, hidden 256,256, obs 48, action 5) and prints, from
the compiled HLO, the number of fusions and dots in the entry computation and XLA's
`cost_analysis` FLOPs and bytes accessed. On a GPU a single-run update is roughly bounded below
by (kernels x launch latency) and a vmapped one by (bytes / memory bandwidth), so these numbers
say which to cut (NOTES 2026-12-17c: refhil ~1,500 fusions and 874 MB per update on CPU).

    python -m benchmarks.update_cost --variants refhil --dots 12

adds, per variant, the matmuls of the traced update (every `dot_general` of its jaxpr, nested
jaxprs included, before XLA: no compile), grouped by operand shapes, largest FLOPs first: where
the arithmetic of an update goes, independent of the backend.
"""
from __future__ import annotations

import argparse
import collections
import math
import re
import time

import jax
import jax.extend.core

import refhil_jax
from benchmarks import learner_throughput as lt


_LT = lt.parse_args([])     # the learner_throughput sizes, kept in one place


def _update_args(variant, obs, act, K, batch, hidden):
    """`(agent.update, its arguments)` at these sizes; the state as shapes only (nothing runs)."""
    agent = refhil_jax.make_agent(variant, obs, act, K=K, hidden=tuple(hidden))
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    batches = lt.jax_batches(lt.random_batch_arrays(1, batch, obs, act))
    return agent.update, (state, batches, jax.random.PRNGKey(1))


def update_cost(variant: str, obs: int = _LT.obs_dim, act: int = _LT.act_dim, K: int = _LT.K,
                batch: int = _LT.batch, hidden=(256, 256)) -> dict:
    """Counts and XLA cost analysis of one compiled update of `variant`."""
    update, args = _update_args(variant, obs, act, K, batch, hidden)
    t0 = time.time()
    compiled = jax.jit(update).lower(*args).compile()
    seconds = time.time() - t0
    txt = compiled.as_text()
    entry = txt[txt.index("ENTRY"):]
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return dict(variant=variant, fusions=len(re.findall(r" fusion\(", entry)),
                fusions_all=len(re.findall(r" fusion\(", txt)),
                custom_calls=len(re.findall(r" custom-call\(", txt)),
                dots=len(re.findall(r" dot\(", txt)), whiles=len(re.findall(r" while\(", txt)),
                gflop=float(cost.get("flops", 0.0)) / 1e9,
                mbytes=float(cost.get("bytes accessed", 0.0)) / 1e6, compile_s=seconds)


def _sub_jaxprs(eqn):
    """The jaxprs nested in one equation's params (pjit, scan, cond, custom_vjp, ...)."""
    for v in eqn.params.values():
        for x in (v if isinstance(v, (list, tuple)) else (v,)):
            if isinstance(x, jax.extend.core.ClosedJaxpr):
                yield x.jaxpr
            elif isinstance(x, jax.extend.core.Jaxpr):
                yield x


def dot_breakdown(variant: str, obs: int = _LT.obs_dim, act: int = _LT.act_dim, K: int = _LT.K,
                  batch: int = _LT.batch, hidden=(256, 256)) -> list:
    """`[(lhs shape, rhs shape, count, GFLOP)]` of the update's `dot_general`s, largest first.

    FLOPs of one dot = 2 x (product of the output shape) x (product of the contracted sizes).
    Traced, not compiled: XLA may fuse or rewrite dots, but not change this arithmetic.
    """
    update, args = _update_args(variant, obs, act, K, batch, hidden)
    closed = jax.make_jaxpr(update)(*args)
    groups = collections.defaultdict(lambda: [0, 0.0])

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                (lc, _), _ = eqn.params["dimension_numbers"]
                lhs, rhs = (tuple(v.aval.shape) for v in eqn.invars)
                out = eqn.outvars[0].aval.shape
                flop = 2.0 * math.prod(out) * math.prod(lhs[d] for d in lc)
                groups[(lhs, rhs)][0] += 1
                groups[(lhs, rhs)][1] += flop / 1e9
            for sub in _sub_jaxprs(eqn):
                walk(sub)

    walk(closed.jaxpr)
    return sorted(((l, r, n, g) for (l, r), (n, g) in groups.items()), key=lambda t: -t[3])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--variants", default=",".join(refhil_jax.VARIANTS))
    ap.add_argument("--K", type=int, default=_LT.K)
    ap.add_argument("--batch", type=int, default=_LT.batch)
    ap.add_argument("--hidden", default="256,256")
    ap.add_argument("--dots", type=int, default=0, metavar="N",
                    help="also list each variant's N largest matmul groups (traced, no compile)")
    args = ap.parse_args(argv)
    if args.dots < 0:
        raise SystemExit(f"--dots must be >= 0, got {args.dots}")
    hidden = tuple(int(h) for h in args.hidden.split(","))
    names = args.variants.split(",")
    bad = [v for v in names if v not in refhil_jax.VARIANTS]
    if bad:
        raise SystemExit(f"unknown variant(s) {bad}; valid: {refhil_jax.VARIANTS}")
    rows = [update_cost(v, K=args.K, batch=args.batch, hidden=hidden) for v in names]
    print(f"\nbackend {jax.default_backend()} ({jax.devices()[0].device_kind}), jax {jax.__version__}; "
          f"batch {args.batch} x 6 buffers, K={args.K}, hidden={hidden}, obs {_LT.obs_dim}, "
          f"action {_LT.act_dim}\n")
    print("| variant | fusions (entry) | fusions (all) | custom-calls | dots (all) | while loops | GFLOP / update | MB accessed / update | compile s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['variant']} | {r['fusions']} | {r['fusions_all']} | {r['custom_calls']} | {r['dots']} | {r['whiles']} | {r['gflop']:.2f} | "
              f"{r['mbytes']:.1f} | {r['compile_s']:.1f} |")
    if not args.dots:
        return rows
    for v in names:
        groups = dot_breakdown(v, K=args.K, batch=args.batch, hidden=hidden)
        total = sum(g for *_, g in groups)
        print(f"\n{v}: {sum(n for _, _, n, _ in groups)} dot_generals, {total:.2f} GFLOP per update "
              f"(traced); the {min(args.dots, len(groups))} largest of {len(groups)} shape groups:\n")
        print("| lhs | rhs | count | GFLOP | share |")
        print("|---|---|---:|---:|---:|")
        for lhs, rhs, n, g in groups[:args.dots]:
            print(f"| {lhs} | {rhs} | {n} | {g:.3f} | {g / total:.1%} |")
    return rows


if __name__ == "__main__":
    main()
