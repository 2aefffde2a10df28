#!/usr/bin/env python3
"""Reads server_bench's JSON lines and prints its figures as markdown tables."""
import json
import sys


def main(paths):
    rows = []
    for path in paths:
        with open(path) as f:
            rows += [json.loads(line) for line in f if line.strip()]
    by = lambda phase: [r for r in rows if r["phase"] == phase]

    if by("ingest"):
        print("| sequence | res (m) | scans (distinct) | points | gRPC end to end s | in-process s | ratio | ack p50 ms | ack p90 ms | nodes gRPC / in-process | load |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for r in by("ingest"):
            print(f"| {r['sequence']} | {r['resolution']} | {r['scans']} ({r['distinct_frames']}) | "
                  f"{r['points'] / 1e6:.2f} M | {r['grpc_s']:.3f} | {r['inprocess_s']:.3f} | "
                  f"{r['ratio']:.2f}x | {1e3 * r['ack_p50_s']:.1f} | {1e3 * r['ack_p90_s']:.1f} | "
                  f"{r['grpc_nodes']:.0f} / {r['inprocess_nodes']:.0f} | {r['load_before'].split()[0]} |")
        print()
    if by("query"):
        print("| sequence | batch (points) | calls/s | ms/call | points/s | in-process points/s | gRPC / in-process | occupied | load |")
        print("|---|---|---|---|---|---|---|---|---|")
        for r in by("query"):
            print(f"| {r['sequence']} | {r['batch']:.0f} | {r['calls_per_s']:.0f} | {r['call_ms']:.3f} | "
                  f"{r['points_per_s']:.3g} | {r['inprocess_points_per_s']:.3g} | "
                  f"{r['points_per_s'] / r['inprocess_points_per_s']:.3f} | "
                  f"{100 * r['occupied_fraction']:.0f} % | {r['load_before'].split()[0]} |")
        print()
    if by("latency"):
        print("| sequence | single-point QueryPoints | calls | p50 ms | p90 ms | p99 ms | max ms | calls > 50 ms | scans integrated meanwhile | load |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in by("latency"):
            mode = {"idle": "idle, back to back", "ingest": "while ingesting, back to back",
                    "idle_paced": "idle, every 10 ms",
                    "ingest_paced": "while ingesting, every 10 ms"}.get(r["mode"], r["mode"])
            print(f"| {r['sequence']} | {mode} | {r['calls']:.0f} | {r['p50_ms']:.3f} | {r['p90_ms']:.3f} | "
                  f"{r['p99_ms']:.3f} | {r['max_ms']:.1f} | {100 * r.get('over_50ms', 0):.1f} % | {r['scans_integrated_during']:.0f} in {r['wall_s']:.1f} s | "
                  f"{r['load_before'].split()[0]} |")
        print()
        paced = [r for r in by("latency") if "due_p50_ms" in r]
        if paced:
            print("Paced calls measured from when they were due (a call stalled behind an integration delays the ones after it):")
            print()
            print("| sequence | single-point QueryPoints every 10 ms | calls | p50 ms | p99 ms | calls > 50 ms late |")
            print("|---|---|---|---|---|---|")
            for r in paced:
                mode = "while ingesting" if r["mode"].startswith("ingest") else "idle"
                print(f"| {r['sequence']} | {mode} | {r['calls']:.0f} | {r['due_p50_ms']:.3f} | "
                      f"{r['due_p99_ms']:.1f} | {100 * r['due_over_50ms']:.1f} % |")
            print()
    if by("restart"):
        print("| sequence | restart | scans (replayed) | tiles | map MiB | data dir MiB | Start s | first query s | caught up s | store open s | read tiles s | decode tiles s | load |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in by("restart"):
            print(f"| {r['sequence']} | {r['mode']} | {r['scans']} ({r['replayed']}) | {r['tiles']:.0f} | "
                  f"{r['memory_mib']:.1f} | {r['data_dir_mib']:.1f} | {r['start_s']:.3f} | "
                  f"{r['first_query_s']:.3f} | {r['caught_up_s']:.3f} | {r['store_open_s']:.3f} | "
                  f"{r['load_tiles_s']:.3f} | {r['decode_tiles_s']:.3f} | {r['load_before'].split()[0]} |")


if __name__ == "__main__":
    main(sys.argv[1:])
