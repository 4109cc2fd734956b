"""Where a profiled program's time goes: a ``jax.profiler`` trace summarised per thread and per op name.

    python benchmarks/trace_summary.py TRACE_DIR [--top 30]

``TRACE_DIR`` is what ``jax.profiler.trace(dir, create_perfetto_trace=True)`` wrote (the newest
``perfetto_trace.json.gz`` under it is read). On the GPU the device streams are separate threads whose
events are the kernels, so a stream's busy time against the traced wall time says whether the card
works or waits (launch- and sync-bound code keeps it idle), and the top names say which kernels cost.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os


def load_events(trace_dir: str):
    """(events, process names, thread names) of the newest perfetto trace under ``trace_dir``."""
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True),
                   key=os.path.getmtime)
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1], "rt") as fh:
        doc = json.load(fh)
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    procs, threads = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            procs[e["pid"]] = e["args"]["name"]
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            threads[(e["pid"], e["tid"])] = e["args"]["name"]
    return [e for e in events if e.get("ph") == "X"], procs, threads


def busy_us(intervals) -> float:
    """Length of the union of ``(start, duration)`` intervals (nested events counted once)."""
    total, end = 0.0, -float("inf")
    for s, d in sorted(intervals):
        e = s + d
        if s >= end:
            total += d
            end = e
        elif e > end:
            total += e - end
            end = e
    return total


def summarise(trace_dir: str, top: int = 30, device_filter: str = "gpu") -> dict:
    """Per thread: event count, busy time, span; top op names (total us, count) over the device threads
    (processes whose name contains ``device_filter``, case-insensitive; all threads if none match)."""
    events, procs, threads = load_events(trace_dir)
    per_thread = collections.defaultdict(list)
    for e in events:
        per_thread[(e["pid"], e.get("tid"))].append((float(e["ts"]), float(e.get("dur", 0.0))))
    rows = []
    for key, iv in per_thread.items():
        t0 = min(s for s, _ in iv)
        t1 = max(s + d for s, d in iv)
        rows.append(dict(process=procs.get(key[0], str(key[0])), thread=threads.get(key, str(key[1])),
                         events=len(iv), busy_ms=busy_us(iv) / 1e3, span_ms=(t1 - t0) / 1e3))
    rows.sort(key=lambda r: -r["busy_ms"])
    dev_pids = {p for p, n in procs.items() if device_filter.lower() in n.lower()}
    names = collections.defaultdict(lambda: [0.0, 0])
    for e in events:
        if not dev_pids or e["pid"] in dev_pids:
            n = names[e["name"]]
            n[0] += float(e.get("dur", 0.0))
            n[1] += 1
    ops = sorted(({"name": k, "total_ms": v[0] / 1e3, "count": v[1], "mean_us": v[0] / max(v[1], 1)}
                  for k, v in names.items()), key=lambda r: -r["total_ms"])
    return dict(threads=rows, top_ops=ops[:top], device_processes=sorted(procs[p] for p in dev_pids),
                distinct_ops=len(ops), device_events=sum(v[1] for v in names.values()))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("trace_dir")
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--device-filter", default="gpu")
    a = ap.parse_args()
    s = summarise(a.trace_dir, a.top, a.device_filter)
    print("| process | thread | events | busy ms | span ms |\n| --- | --- | --- | --- | --- |")
    for r in s["threads"][:20]:
        print(f"| {r['process']} | {r['thread']} | {r['events']} | {r['busy_ms']:.2f} | {r['span_ms']:.2f} |")
    print(f"\n{s['device_events']} events, {s['distinct_ops']} distinct names on {s['device_processes']}\n")
    print("| op | total ms | count | mean us |\n| --- | --- | --- | --- |")
    for r in s["top_ops"]:
        print(f"| {r['name'][:90]} | {r['total_ms']:.2f} | {r['count']} | {r['mean_us']:.1f} |")


if __name__ == "__main__":
    main()
