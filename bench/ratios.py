#!/usr/bin/env python3
"""Reads Google Benchmark JSON (with repetitions) and prints medians and ratios against OctoMap."""
import json
import sys


def main(path):
    with open(path) as f:
        runs = json.load(f)["benchmarks"]
    med = {}
    for r in runs:
        impl, seq, res = r["run_name"].split("/")[:3]
        if impl.startswith("rss_"):  # run once: the run itself
            if r.get("run_type") != "aggregate":
                med[(impl, seq, res)] = r
            continue
        if r.get("aggregate_name") != "median":
            continue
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
    # Resident memory of one map in a fresh process, and each one's own accounting.
    rows = [(seq, res, med.get(("rss_octomap", seq, res)), med.get(("rss_semmap", seq, res)),
             med.get(("rss_semmap_full", seq, res)))
            for seq, res in keys]
    rows = [r for r in rows if r[2] and r[3]]
    if rows:
        mib = 2**20
        print()
        print("| sequence | res (m) | OctoMap RSS MiB | top-4 RSS MiB | RSS ratio | OctoMap acct MiB | top-4 acct MiB | acct ratio | full RSS MiB | full RSS ratio | full acct ratio |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for seq, res, o, s, f in rows:
            full = (f"{f['rss_bytes'] / mib:.1f} | {f['rss_bytes'] / o['rss_bytes']:.2f} | "
                    f"{f['memory_bytes'] / o['memory_bytes']:.2f}") if f else "- | - | -"
            print(f"| {seq} | {res} | {o['rss_bytes'] / mib:.1f} | {s['rss_bytes'] / mib:.1f} | {s['rss_bytes'] / o['rss_bytes']:.2f} | {o['memory_bytes'] / mib:.1f} | {s['memory_bytes'] / mib:.1f} | {s['memory_bytes'] / o['memory_bytes']:.2f} | {full} |")
        # Bytes on disk per occupied leaf: semmap's tile data (.smap, checkpoints), OctoMap's .ot.
        if all("file_bytes" in r[3] for r in rows):
            print()
            print("| sequence | res (m) | occupied leaves | OctoMap .ot B/occupied | top-4 tiles B/occupied | full tiles B/occupied |")
            print("|---|---|---|---|---|---|")
            for seq, res, o, s, f in rows:
                per = lambda r: f"{r['file_bytes'] / r['occupied_leaves']:.1f}" if r and r.get("occupied_leaves") else "-"
                print(f"| {seq} | {res} | {s['occupied_leaves']:.0f} | {per(o)} | {per(s)} | {per(f)} |")


if __name__ == "__main__":
    main(sys.argv[1])
