"""Where the time of one compiled learner update goes: kernels per update, their busy time, the
idle gaps between them, and the kernel groups that cost most, from a JAX profiler trace.

    python -m benchmarks.kernel_profile --variant refhil
    XLA_FLAGS=--xla_gpu_enable_cublaslt=true python -m benchmarks.kernel_profile --label cublaslt

Compiles `--scan` updates of `refhil_jax.make_agent(variant)` in one `lax.scan` (as the jitted
training loop runs them) at the `benchmarks.learner_throughput` sizes, times `--calls` calls
(updates/s, as learner_throughput's lax.scan row), then traces `--trace-calls` more with
`jax.profiler` and reads the trace back (`jax.profiler.ProfileData`). On a GPU the kernels are
the events of the device plane's stream lines; on CPU, the XLA thunks of the host plane. Per
update it reports:

* `kernels`: kernel launches; `busy_us`: time some kernel ran (union of intervals);
  `span_us`: first kernel start to last kernel end over the traced calls, / updates;
  `gap_us` = span - busy: where the device waited (launch latency, host work).
* the `--top` groups by busy time: the HLO op of each kernel (`hlo_op` stat, trailing numbers
  removed, so `loop_add_fusion.12` and `loop_add_fusion.3` are one group), with launches per
  update and mean duration.
* from the compiled HLO text: fusions by kind (kLoop, kInput = reductions, kOutput, kCustom),
  dots, and custom-call targets (cuBLAS / cuDNN / Triton GEMMs), so an XLA flag's effect on the
  kernel mix can be read next to its effect on time.

`--out FILE` appends one JSON line per run (label, XLA_FLAGS, every figure above) so several
runs with different `XLA_FLAGS` (each needs its own process) can be tabled side by side;
`--hlo-out FILE` writes the compiled HLO text. Numbers are measurements of this process on this
device: report them with the device, the versions and the sizes (printed in the header).
"""
from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
import tempfile
import time
from typing import Dict, Iterable, List, Tuple

import jax
import jax.numpy as jnp
import numpy as np

import refhil_jax
from benchmarks import learner_throughput as lt

_LT = lt.parse_args([])     # the learner_throughput sizes, kept in one place


def hlo_mix(text: str) -> Dict[str, object]:
    """Fusion kinds, dots and custom-call targets counted in a compiled HLO module's text."""
    kinds = collections.Counter(re.findall(r"\bkind=(k\w+)", text))
    targets = collections.Counter(re.findall(r'custom_call_target="([^"]+)"', text))
    return {"fusions": dict(sorted(kinds.items())), "dots": len(re.findall(r" dot\(", text)),
            "custom_calls": dict(sorted(targets.items()))}


def _group(name: str) -> str:
    """`loop_add_fusion.12` -> `loop_add_fusion`; `gemm_fusion_dot.3.0` -> `gemm_fusion_dot`."""
    return re.sub(r"([._]\d+)+$", "", name)


def _stat(event, key: str):
    for k, v in list(event.stats):
        if k == key:
            return v
    return None


def kernel_events(profile, by: str = "hlo_op") -> Tuple[str, List[Tuple[float, float, str]]]:
    """(where, [(start_ns, duration_ns, hlo op or kernel name)]) of the compute events in a trace:
    the stream lines of the first GPU plane, else the host plane's XLA thunks (CPU). `by`
    "name": a GPU event is named by its kernel (a custom call's kernels, e.g. MuJoCo Warp's,
    one by one) instead of the HLO op that launched it."""
    if by not in ("hlo_op", "name"):
        raise ValueError(f"by={by!r} must be 'hlo_op' or 'name'")
    gpu = [p for p in profile.planes if p.name.startswith("/device:GPU")]
    out: List[Tuple[float, float, str]] = []
    if gpu:
        plane = gpu[0]
        lines = [ln for ln in plane.lines if ln.name.startswith("Stream")]
        if not lines:   # other trace layouts: everything but the derived summary lines
            lines = [ln for ln in plane.lines
                     if ln.name not in ("Steps", "XLA Modules", "XLA Ops", "Framework Ops",
                                        "Framework Name Scope", "Source code", "Launch Stats")]
        for ln in lines:
            for e in ln.events:
                op = _stat(e, "hlo_op") if by == "hlo_op" else None
                out.append((e.start_ns, e.duration_ns, str(op or e.name)))
        return plane.name, out
    for plane in profile.planes:
        if plane.name != "/host:CPU":
            continue
        for ln in plane.lines:
            if not ln.name.startswith("tf_XLA"):
                continue
            for e in ln.events:
                op = _stat(e, "hlo_op")
                if op is not None and not e.name.startswith("end:"):
                    out.append((e.start_ns, e.duration_ns, str(op)))
    return "/host:CPU", out


def _idle_before(events: Iterable[Tuple[float, float, str]]) -> List[Tuple[str, float]]:
    """(name, idle ns) for each event that starts after every earlier-starting one has ended."""
    out, end = [], None
    for s, d, name in sorted(events):
        if end is not None and s > end:
            out.append((name, s - end))
        end = s + d if end is None else max(end, s + d)
    return out


def busy_ns(events: Iterable[Tuple[float, float, str]]) -> float:
    """Length of the union of the events' [start, start + duration) intervals."""
    events = list(events)
    if not events:
        return 0.0
    span = max(s + d for s, d, _ in events) - min(s for s, _, _ in events)
    return span - sum(w for _, w in _idle_before(events))


def summarise(events: List[Tuple[float, float, str]], updates: int, top: int) -> Dict[str, object]:
    """Per-update kernel figures and the `top` groups by busy time (see the module doc)."""
    if not events or updates < 1:
        raise ValueError(f"no kernel events in the trace ({len(events)}) or updates={updates}")
    span = max(s + d for s, d, _ in events) - min(s for s, _, _ in events)
    idle = _idle_before(events)
    busy = span - sum(w for _, w in idle)
    groups: Dict[str, List[float]] = collections.defaultdict(list)
    for _, d, name in events:
        groups[_group(name)].append(d)
    rows = sorted(((k, len(v) / updates, sum(v) / updates / 1e3, float(np.mean(v)) / 1e3)
                   for k, v in groups.items()), key=lambda r: -r[2])
    # idle time before each kernel (from the latest end so far), summed per kernel group
    waits: Dict[str, List[float]] = collections.defaultdict(list)
    for name, w in idle:
        waits[_group(name)].append(w)
    gap_rows = sorted(((k, len(v) / updates, sum(v) / updates / 1e3) for k, v in waits.items()),
                      key=lambda r: -r[2])
    return {"kernels": len(events) / updates, "busy_us": busy / updates / 1e3,
            "span_us": span / updates / 1e3, "gap_us": (span - busy) / updates / 1e3,
            "mean_kernel_us": float(np.mean([d for _, d, _ in events])) / 1e3,
            "top": [dict(group=k, per_update=n, us=us, mean_us=m) for k, n, us, m in rows[:top]],
            "waits": [dict(group=k, per_update=n, us=us) for k, n, us in gap_rows[:top]]}


def trace_profile(fn):
    """Run `fn()` (which must block until its device work is done) under `jax.profiler`; the
    trace as a `jax.profiler.ProfileData` (read it with `kernel_events`)."""
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            fn()
        files = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
        if not files:
            raise RuntimeError(f"jax.profiler wrote no .xplane.pb under {d}")
        return jax.profiler.ProfileData.from_file(files[0])


def profile_update(variant: str, scan: int, calls: int, trace_calls: int, batch: int, K: int,
                   hidden, obs: int, act: int, top: int = 25, unroll: int = 1,
                   metrics: str = "stack", **agent_kw):
    """Compile, time and trace `scan` updates per call; returns (result dict, compiled HLO text).

    `unroll`: `lax.scan`'s unroll. `metrics`: "stack" keeps every update's metrics as the scan's
    outputs (as `learner_throughput`), "sum" sums them in the carry (as `refhil_jax.train`)."""
    if metrics not in ("stack", "sum"):
        raise ValueError(f"metrics={metrics!r}: must be 'stack' or 'sum'")
    agent = refhil_jax.make_agent(variant, obs, act, K=K, hidden=tuple(hidden), **agent_kw)
    state = jax.jit(agent.init)(jax.random.PRNGKey(0))
    batches = lt.jax_batches(lt.random_batch_arrays(1, batch, obs, act))

    def many(state, batches, key):
        keys = jax.random.split(key, scan)
        if metrics == "stack":
            state, ms = jax.lax.scan(lambda st, k: agent.update(st, batches, k), state, keys,
                                     unroll=unroll)
            return state, jax.tree.map(lambda x: x[-1], ms)

        def body(carry, k):
            st, total = carry
            st, m = agent.update(st, batches, k)
            return (st, jax.tree.map(jnp.add, total, m)), None

        _, m0 = jax.eval_shape(agent.update, state, batches, key)
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), m0)
        (state, total), _ = jax.lax.scan(body, (state, zeros), keys, unroll=unroll)
        return state, total

    donate = () if jax.default_backend() == "cpu" else (0,)
    t0 = time.perf_counter()
    compiled = jax.jit(many, donate_argnums=donate).lower(
        state, batches, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    text = compiled.as_text()
    keys = jax.random.split(jax.random.PRNGKey(2), 1 + calls + trace_calls)
    state, m = compiled(state, batches, keys[0])     # warm
    jax.block_until_ready((state, m))
    t0 = time.perf_counter()
    for k in keys[1:1 + calls]:
        state, m = compiled(state, batches, k)
    jax.block_until_ready((state, m))
    rate = calls * scan / (time.perf_counter() - t0)
    def traced():
        st, mm = state, m
        for k in keys[1 + calls:]:
            st, mm = compiled(st, batches, k)
        jax.block_until_ready((st, mm))

    where, events = kernel_events(trace_profile(traced))
    result = {"variant": variant, "unroll": unroll, "metrics": metrics, "updates_per_s": rate, "compile_s": compile_s, "plane": where,
              **summarise(events, trace_calls * scan, top=top), **hlo_mix(text)}
    return result, text


def markdown(r: Dict[str, object]) -> str:
    cfg = "".join(f" {k}={v}" for k, v in (r.get("config") or {}).items())
    lines = [f"### {r['label']}: {r['variant']}{cfg} on {r['device']} (jax {r['jax']})",
             f"XLA_FLAGS={r['xla_flags']!r}; batch {r['batch']} x 6 buffers, K {r['K']}, hidden "
             f"{r['hidden']}, {r['scan']} updates per call in lax.scan (unroll {r['unroll']}, "
             f"metrics {r['metrics']})",
             "",
             f"- **{r['updates_per_s']:.1f} updates/s** (compile {r['compile_s']:.1f} s); per update: "
             f"{r['kernels']:.1f} kernels, busy {r['busy_us']:.1f} us, span {r['span_us']:.1f} us, "
             f"gap {r['gap_us']:.1f} us, mean kernel {r['mean_kernel_us']:.2f} us ({r['plane']})",
             f"- HLO: fusions {r['fusions']}, dots {r['dots']}, custom calls {r['custom_calls']}",
             "",
             "| kernel group | per update | us per update | mean us |",
             "|---|---:|---:|---:|"]
    lines += [f"| {t['group']} | {t['per_update']:.1f} | {t['us']:.1f} | {t['mean_us']:.2f} |"
              for t in r["top"]]
    lines += ["", "| idle before kernel group | waits per update | idle us per update |",
              "|---|---:|---:|"]
    lines += [f"| {t['group']} | {t['per_update']:.1f} | {t['us']:.1f} |" for t in r["waits"]]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--variant", default="refhil", choices=refhil_jax.VARIANTS)
    ap.add_argument("--label", default="default", help="name of this run in the table / JSON")
    ap.add_argument("--scan", type=int, default=_LT.scan, help="updates per call (50)")
    ap.add_argument("--calls", type=int, default=5, help="timed calls (5)")
    ap.add_argument("--trace-calls", type=int, default=2, help="traced calls (2)")
    ap.add_argument("--batch", type=int, default=_LT.batch)
    ap.add_argument("--K", type=int, default=_LT.K)
    ap.add_argument("--hidden", default="256,256")
    ap.add_argument("--unroll", type=int, default=1, help="lax.scan unroll (1)")
    ap.add_argument("--metrics", default="stack", choices=("stack", "sum"),
                    help="stack: metrics as scan outputs (learner_throughput); sum: summed in "
                         "the carry (refhil_jax.train)")
    ap.add_argument("--config", default=None, metavar="JSON",
                    help="Config fields of the agent, e.g. '{\"stage_order\": \"parallel\"}'")
    ap.add_argument("--top", type=int, default=25, help="kernel groups listed (25)")
    ap.add_argument("--out", default=None, help="append the result as one JSON line here")
    ap.add_argument("--hlo-out", default=None, help="write the compiled HLO text here")
    args = ap.parse_args(argv)
    if min(args.scan, args.calls, args.trace_calls, args.batch, args.K, args.top, args.unroll) < 1:
        ap.error("--scan, --calls, --trace-calls, --batch, --K, --top and --unroll must be >= 1")
    hidden = tuple(int(h) for h in args.hidden.split(","))
    try:
        agent_kw = lt.config_json(args.config) if args.config else {}
    except ValueError as e:
        ap.error(str(e))
    r, text = profile_update(args.variant, args.scan, args.calls, args.trace_calls, args.batch,
                             args.K, hidden, _LT.obs_dim, _LT.act_dim, top=args.top,
                             unroll=args.unroll, metrics=args.metrics, **agent_kw)
    r.update(label=args.label, config=agent_kw, xla_flags=os.environ.get("XLA_FLAGS", ""),
             jax=jax.__version__, device=jax.devices()[0].device_kind, batch=args.batch, K=args.K,
             hidden=",".join(map(str, hidden)), scan=args.scan)
    print(markdown(r), flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.write(json.dumps(r) + "\n")
    if args.hlo_out:
        with open(args.hlo_out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
