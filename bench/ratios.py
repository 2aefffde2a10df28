#!/usr/bin/env python3
"""Reads Google Benchmark JSON (with repetitions) and prints medians and ratios against OctoMap."""
import json
import sys


def main(path):
    with open(path) as f:
        runs = json.load(f)["benchmarks"]
    med = {}
    for r in runs:
        if r.get("aggregate_name") != "median":
            continue
        impl, seq, res = r["run_name"].split("/")[:3]
        med[(impl, seq, res)] = r
    keys = sorted({(s, r) for (_, s, r) in med})
    print("| sequence | res (m) | OctoMap s/scan | semmap s/scan | speed-up | no labels | speed-up | 2 threads | speed-up | OctoMap MiB | semmap MiB | memory ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for seq, res in keys:
        o = med.get(("octomap", seq, res))
        s = med.get(("semmap", seq, res))
        n = med.get(("semmap_nolabels", seq, res))
        t = med.get(("semmap_2threads", seq, res))
        if not (o and s and n and t):
            continue
        os_, ss, ns, ts = o["s_per_scan"], s["s_per_scan"], n["s_per_scan"], t["s_per_scan"]
        om, sm = o["memory_bytes"] / 2**20, s["memory_bytes"] / 2**20
        print(f"| {seq} | {res} | {os_:.3f} | {ss:.3f} | {os_ / ss:.2f}x | {ns:.3f} | {os_ / ns:.2f}x | {ts:.3f} | {os_ / ts:.2f}x | {om:.1f} | {sm:.1f} | {sm / om:.2f} |")
    # The default tile_depth against one tile per super-tile (tile_depth 16), same run.
    rows = [(seq, res, med[("semmap", seq, res)], med[("semmap_tiles16", seq, res)])
            for seq, res in keys
            if ("semmap", seq, res) in med and ("semmap_tiles16", seq, res) in med]
    if rows:
        print()
        print("| sequence | res (m) | default tiles s/scan | tile_depth 16 s/scan | default / 16 |")
        print("|---|---|---|---|---|")
        for seq, res, s, t in rows:
            print(f"| {seq} | {res} | {s['s_per_scan']:.4f} | {t['s_per_scan']:.4f} | {s['s_per_scan'] / t['s_per_scan']:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1])
