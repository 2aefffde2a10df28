#!/usr/bin/env python3
"""Reads server_bench's JSON lines and prints its figures as markdown tables."""
import json
import sys


def table(columns, rows):
    """A markdown table: the header cells, then one list of cells per row."""
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for cells in rows:
        print("| " + " | ".join(cells) + " |")
    print()


def load(r):
    return r["load_before"].split()[0]


def main(paths):
    rows = []
    for path in paths:
        with open(path) as f:
            rows += [json.loads(line) for line in f if line.strip()]
    by = lambda phase: [r for r in rows if r["phase"] == phase]

    if by("ingest"):
        table(["sequence", "res (m)", "scans (distinct)", "points", "gRPC end to end s",
               "in-process s", "ratio", "ack p50 ms", "ack p90 ms", "nodes gRPC / in-process",
               "load"],
              [[r["sequence"], f"{r['resolution']}", f"{r['scans']} ({r['distinct_frames']})",
                f"{r['points'] / 1e6:.2f} M", f"{r['grpc_s']:.3f}", f"{r['inprocess_s']:.3f}",
                f"{r['ratio']:.2f}x", f"{1e3 * r['ack_p50_s']:.1f}", f"{1e3 * r['ack_p90_s']:.1f}",
                f"{r['grpc_nodes']:.0f} / {r['inprocess_nodes']:.0f}", load(r)]
               for r in by("ingest")])
    if by("query"):
        table(["sequence", "batch (points)", "calls/s", "ms/call", "points/s",
               "gRPC floor ms/call", "ms/call / floor", "floor points/s",
               "in-process points/s (QueryBatch)", "QueryBatch points per CPU s",
               "in-process points/s (Query)",
               "gRPC / in-process", "occupied", "load"],
              [[r["sequence"], f"{r['batch']:.0f}", f"{r['calls_per_s']:.0f}",
                f"{r['call_ms']:.3f}", f"{r['points_per_s']:.3g}",
                f"{r['floor_call_ms']:.3f}", f"{r['call_vs_floor']:.2f}x",
                f"{r['floor_points_per_s']:.3g}",
                f"{r['inprocess_points_per_s']:.3g}",
                f"{r.get('inprocess_cpu_points_per_s', float('nan')):.3g}",
                f"{r['inprocess_single_points_per_s']:.3g}",
                f"{r['points_per_s'] / r['inprocess_points_per_s']:.3f}",
                f"{100 * r['occupied_fraction']:.0f} %", load(r)]
               for r in by("query")])
    if by("latency"):
        modes = {"idle": "idle, back to back", "ingest": "while ingesting, back to back",
                 "idle_paced": "idle, paced", "ingest_paced": "while ingesting, paced"}
        # The mode's name without its RPC's prefix (region_, surface_, plan_).
        mode = lambda r: modes.get(r["mode"].split("_", 1)[1] if r["mode"].startswith(
            ("region_", "surface_", "plan_")) else r["mode"], r["mode"])
        period = lambda r: f"every {r.get('period_ms', 10):.0f} ms"
        rpc = lambda r: r.get("rpc", "QueryPoints") + (
            f" ({r['voxels_per_call']:.0f} voxels)" if "voxels_per_call" in r else "")
        table(["sequence", "call", "when", "calls", "p50 ms", "p90 ms", "p99 ms",
               "max ms", "calls > 50 ms", "scans integrated meanwhile", "load"],
              [[r["sequence"], rpc(r), mode(r) + (f" ({period(r)})" if "paced" in r["mode"] else ""),
                f"{r['calls']:.0f}",
                f"{r['p50_ms']:.3f}", f"{r['p90_ms']:.3f}", f"{r['p99_ms']:.3f}",
                f"{r['max_ms']:.1f}", f"{100 * r.get('over_50ms', 0):.1f} %",
                f"{r['scans_integrated_during']:.0f} in {r['wall_s']:.1f} s", load(r)]
               for r in by("latency")])
        paced = [r for r in by("latency") if "due_p50_ms" in r]
        if paced:
            print("Paced calls measured from when they were due (a call stalled behind an integration delays the ones after it):")
            print()
            table(["sequence", "call", "period", "when", "calls", "p50 ms late", "p99 ms late",
                   "max ms late", "calls > 20 ms late", "calls > 50 ms late"],
                  [[r["sequence"], rpc(r), period(r),
                    "while ingesting" if "ingest" in r["mode"] else "idle",
                    f"{r['calls']:.0f}", f"{r['due_p50_ms']:.3f}", f"{r['due_p99_ms']:.1f}",
                    f"{r.get('due_max_ms', float('nan')):.1f}",
                    f"{100 * r.get('due_over_20ms', float('nan')):.1f} %",
                    f"{100 * r['due_over_50ms']:.1f} %"]
                   for r in paced])
        during = [r for r in by("latency") if "block_reads" in r]
        if during:
            print("During ingest: the reads of the tile being applied (let in / refused straddling /"
                  " refused coarse), and per call the CPU and the wait for a core of the threads"
                  " other than the ingest's (handlers, client, gRPC's), the ingest threads' CPU s:")
            print()
            table(["sequence", "call", "when", "ingest nice", "block reads", "refused straddling",
                   "refused coarse", "other threads CPU ms/call", "other threads core wait ms/call",
                   "ingest threads CPU s (core wait s)"],
                  [[r["sequence"], rpc(r), mode(r), f"{r.get('ingest_nice', -1):.0f}",
                    f"{r['block_reads']:.0f}", f"{r['block_refused_straddling']:.0f}",
                    f"{r['block_refused_coarse']:.0f}",
                    f"{r.get('other_threads_cpu_ms_per_call', float('nan')):.3f}",
                    f"{r.get('other_threads_core_wait_ms_per_call', float('nan')):.3f}",
                    f"{r.get('ingest_threads_cpu_s', float('nan')):.1f}"
                    f" ({r.get('ingest_threads_core_wait_s', float('nan')):.1f})"]
                   for r in during])
    if by("restart"):
        table(["sequence", "restart", "scans (replayed)", "tiles", "map MiB", "data dir MiB",
               "Start s", "first query s", "caught up s", "store open s", "read index ms",
               "install evicted ms", "read tiles s", "decode tiles s", "load"],
              [[r["sequence"], r["mode"], f"{r['scans']} ({r['replayed']})", f"{r['tiles']:.0f}",
                f"{r['memory_mib']:.1f}", f"{r['data_dir_mib']:.1f}", f"{r['start_s']:.3f}",
                f"{r['first_query_s']:.3f}", f"{r['caught_up_s']:.3f}",
                f"{r['store_open_s']:.3f}",
                f"{1e3 * r['read_index_s']:.2f}" if "read_index_s" in r else "-",
                f"{1e3 * r['install_evicted_s']:.2f}" if "install_evicted_s" in r else "-",
                f"{r['load_tiles_s']:.3f}",
                f"{r['decode_tiles_s']:.3f}", load(r)]
               for r in by("restart")])


if __name__ == "__main__":
    main(sys.argv[1:])
