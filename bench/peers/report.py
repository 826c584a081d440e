#!/usr/bin/python3
"""Prints scripts/bench-peers' table from the per-preset result files and writes its JSON rows.

    /usr/bin/python3 bench/peers/report.py RUN_DIR [RUN_DIR ...] [--json OUT.json] [--bandwidth-gbs 30,61]

Each RUN_DIR holds meta.json (preset, threads, load average, step weight bytes), ours.json (`wam bench --json`),
torch-fp32.json / torch-bf16.json (torch_peer.py) and ort-fp32.json (ort_peer.mjs); a missing peer file is a
skipped peer, whose reason meta.json["skipped"] gives. Rows: preset, policy (fixed:K, adaptive), impl (ours,
torch-fp32, torch-bf16, ort-fp32), threads, step_ms and call_ms (p50; null where not measured), plus what each
impl's thread setting was. ONNX Runtime runs the exported step alone, so it has a step figure (the same one in
every policy's rows) and no call figure. speedup = peer p50 / ours p50 on the same preset and policy.
"""

import argparse
import json
import os
import sys

IMPLS = ("ours", "torch-fp32", "torch-bf16", "ort-fp32")


def load(path):
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def p50(x):
    return None if x is None else x["p50"]


def rows_of(run_dir):
    meta = load(os.path.join(run_dir, "meta.json"))
    if meta is None:
        raise SystemExit(f"report: {run_dir}: no meta.json (not a bench-peers run directory)")
    preset, threads = meta["preset"], meta["threads"]
    rows, notes = [], []
    ours = load(os.path.join(run_dir, "ours.json"))
    policies = [f"fixed:{k}" for k in meta["budgets"]] + ["adaptive"]
    if ours:
        for b in ours["budgets"]:
            rows.append(dict(policy=f"fixed:{b['budget']}", impl="ours", step_ms=p50(b["step_ms"]),
                             call_ms=p50(b["call_ms"]), setting=f"engine pool {ours['threads']}, {ours['isa']}"))
        for p in ours.get("policies", []):
            if p["policy"] == "adaptive":
                rows.append(dict(policy="adaptive", impl="ours", step_ms=p50(p.get("step_ms")), call_ms=p50(p["call_ms"]),
                                 mean_budget=p.get("mean_budget"), budget_histogram=p.get("budget_histogram"),
                                 setting=f"engine pool {ours['threads']}, {ours['isa']}"))
    for impl in ("torch-fp32", "torch-bf16"):
        t = load(os.path.join(run_dir, f"{impl}.json"))
        if not t:
            continue
        probe = {k: round(v, 1) for k, v in t.get("thread_probe_step_ms", {}).items()}
        setting = f"torch.set_num_threads({t['torch_threads']})" + (f" (probe step ms {probe})" if probe else "")
        if impl == "torch-fp32":
            setting += f", OpenBLAS ({t['openblas_coretype']}) own threads"
        setting += f"; {t['precision']}"
        for r in t["rows"]:
            row = dict(policy=r["policy"], impl=impl, step_ms=p50(r["step_ms"]), call_ms=p50(r["call_ms"]), setting=setting)
            if r["policy"] == "adaptive":
                row["mean_budget"] = r["mean_budget"]
            rows.append(row)
    o = load(os.path.join(run_dir, "ort-fp32.json"))
    if o:
        for policy in policies:
            rows.append(dict(policy=policy, impl="ort-fp32", step_ms=p50(o["step_ms"]), call_ms=None,
                             setting=f"intraOpNumThreads {o['intra_op_threads']} (fastest of "
                                     f"{[t['intra_op_threads'] for t in o.get('tried', [])]}; step only)"))
    for r in rows:
        r.update(preset=preset, threads=threads)
    notes += [f"{preset}: {k} skipped: {v}" for k, v in meta.get("skipped", {}).items()]
    return meta, rows, notes


def fmt(x, digits=2):
    return "–" if x is None else f"{x:.{digits}f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--json")
    ap.add_argument("--bandwidth-gbs", default="30,61",
                    help="read bandwidths for the step's bound (30: the issue's; 61: performance.md's 2-thread figure here)")
    args = ap.parse_args(argv)

    all_rows, metas, notes = [], [], []
    for d in args.run_dirs:
        meta, rows, n = rows_of(d)
        metas.append(meta)
        all_rows += rows
        notes += n
    order = {i: n for n, i in enumerate(IMPLS)}
    pol_key = lambda p: (1, 0) if p == "adaptive" else (0, int(p.split(":")[1]))
    all_rows.sort(key=lambda r: ([m["preset"] for m in metas].index(r["preset"]), pol_key(r["policy"]), order[r["impl"]]))
    ours = {(r["preset"], r["policy"]): r for r in all_rows if r["impl"] == "ours"}
    for r in all_rows:
        o = ours.get((r["preset"], r["policy"]))
        for what in ("step_ms", "call_ms"):
            ok = o is not None and r["impl"] != "ours" and r[what] is not None and o[what]
            r[f"speedup_{what[:-3]}"] = r[what] / o[what] if ok else None

    head = f"{'preset':<7} {'policy':<9} {'impl':<11} {'thr':>3} {'step p50 ms':>12} {'call p50 ms':>12} " \
           f"{'peer/ours step':>14} {'peer/ours call':>14}  setting"
    print(head)
    print("-" * len(head))
    for r in all_rows:
        extra = f"  (mean K {r['mean_budget']:.2f})" if r.get("mean_budget") is not None else ""
        print(f"{r['preset']:<7} {r['policy']:<9} {r['impl']:<11} {r['threads']:>3} {fmt(r['step_ms']):>12} "
              f"{fmt(r['call_ms']):>12} {fmt(r['speedup_step']):>14} {fmt(r['speedup_call']):>14}  {r['setting']}{extra}")
    for m in metas:
        ours_steps = [r["step_ms"] for r in all_rows if r["preset"] == m["preset"] and r["impl"] == "ours"
                      and r["policy"].startswith("fixed:") and r["step_ms"]]
        line = f"{m['preset']}: load average {m['loadavg_start']} at start, {m.get('loadavg_end', '?')} at end"
        if ours_steps and m.get("step_weight_bytes"):
            step = sorted(ours_steps)[len(ours_steps) // 2]
            gb = m["step_weight_bytes"] / 1e9
            bounds = [f"{step / (gb / float(bw) * 1e3):.2f}x the bound at {bw} GB/s ({gb / float(bw) * 1e3:.3g} ms)"
                      for bw in args.bandwidth_gbs.split(",")]
            line += f"; ours per step {step:.2f} ms for {gb:.3f} GB of step weights = " + ", ".join(bounds)
        print(line)
    for n in notes:
        print(n)
    if args.json:
        keep = ("preset", "policy", "impl", "threads", "step_ms", "call_ms", "speedup_step", "speedup_call", "setting",
                "mean_budget")
        out = {"rows": [{k: r.get(k) for k in keep} for r in all_rows], "runs": metas}
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
