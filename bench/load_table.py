#!/usr/bin/env python3
"""Markdown tables of a bench/run_load_bench output folder.

Usage: load_table.py OUT_DIR            the tables of every run in OUT_DIR
       load_table.py --sustainable FILE  "yes" when the load_gen run in FILE (--ingest-rate)
                                         sustained its offered rate, else "no"

A rate is sustainable when the server took every offered scan without a full-queue refusal
(no RESOURCE_EXHAUSTED), acknowledged at least 95 % of the offered rate, at most 1 % of the scans
were sent over a second late (every ingest client busy), and the queue (acknowledged minus
integrated scans) did not grow: its least-squares slope over the second half of the run is at
most 2 % of the offered rate.
"""
import json
import os
import sys


def load(path):
    with open(path) as f:
        return json.load(f)


def sustainable(j):
    offered = j["ingest"]["offered_per_s"]
    if offered <= 0:
        return False
    ingest = j["rpcs"].get("IngestScan", {})
    acked = j["ingest"]["acknowledged"]
    return (ingest.get("retried", 0) == 0 and j["unexpected_total"] == 0
            and j["ingest"]["acked_per_s"] >= 0.95 * offered
            and j["ingest"]["late_offers"] <= 0.01 * max(acked, 1)
            and j["queue"]["slope_second_half_per_s"] <= 0.02 * offered)


def rss_series(path):
    rows = []
    with open(path) as f:
        next(f)
        for line in f:
            p = line.split()
            if len(p) == 4:
                rows.append((float(p[0]), int(p[1]), int(p[2]), int(p[3])))
    return rows


def at(rows, t):
    """The sample nearest to t seconds."""
    return min(rows, key=lambda r: abs(r[0] - t))


def mib(kb):
    return kb / 1024.0


def rpc_table(j):
    out = ["| rpc | calls | ok | retried (hint) | shutdown | unexpected | p50 ms | p99 ms | max ms |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in j["rpcs"].items():
        out.append(f"| {name} | {r['calls']} | {r['ok']} | {r['retried']} | {r['shutdown']} | "
                   f"{r['unexpected']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['max_ms']:.1f} |")
    return out


def summary_line(j):
    i, q = j["ingest"], j["queue"]
    s = (f"{j['clients']} query clients + {j['ingest_clients']} ingest clients on "
         f"{j['channels']} channels, {j['wall_s']:.0f} s, {j['scans']}; "
         f"{i['acknowledged']} scans acknowledged ({i['acked_per_s']:.2f}/s")
    if i["offered_per_s"] > 0:
        s += f" of {i['offered_per_s']:.2f}/s offered, {i['late_offers']} sent late"
    s += (f"), {i['failed_after_ack']} failed after acknowledgement; queue max {q['max']}, "
          f"mean {q['mean']:.1f}; unexpected answers: {j['unexpected_total']}; "
          f"load {j['load_before']} -> {j['load_after']}")
    if j.get("plan_status"):
        s += "; plans " + ", ".join(f"{k} {v}" for k, v in j["plan_status"].items())
    return s


def rss_summary(name, rows, marks):
    """RSS at the given times (seconds), its maximum, and the growth over the last two thirds."""
    if not rows:
        return [f"{name}: no RSS samples"]
    end = rows[-1][0]
    third = at(rows, end / 3)
    last = [r for r in rows if r[0] >= third[0]]
    peak = max(last, key=lambda r: r[1])
    growth = (peak[1] - third[1]) / third[1] * 100
    # The trend as well: a least-squares line through the last two thirds, its rise over them
    # against its value at their start (the maximum alone also measures the calls in flight).
    n = len(last)
    sx = sum(r[0] for r in last)
    sy = sum(r[1] for r in last)
    sxx = sum(r[0] * r[0] for r in last)
    sxy = sum(r[0] * r[1] for r in last)
    d = n * sxx - sx * sx
    slope = (n * sxy - sx * sy) / d if n > 2 and d > 0 else 0.0
    base = (sy - slope * sx) / n + slope * third[0] if n > 0 else third[1]
    trend = slope * (end - third[0]) / base * 100 if base > 0 else 0.0
    cells = [f"{mib(at(rows, t)[1]):.0f} MiB at {t / 60:.0f} min" for t in marks if t <= end + 5]
    top = max(rows, key=lambda r: r[1])
    return [f"{name}: RSS " + ", ".join(cells) + f"; max {mib(top[1]):.0f} MiB at "
            f"{top[0] / 60:.1f} min; VmSize max {mib(max(r[2] for r in rows)):.0f} MiB; threads max "
            f"{max(r[3] for r in rows)}; growth over the last two thirds (max after "
            f"{third[0] / 60:.1f} min against the value then): {growth:+.2f} %, of the "
            f"least-squares trend: {trend:+.2f} %"]


def main(argv):
    if len(argv) == 3 and argv[1] == "--sustainable":
        print("yes" if sustainable(load(argv[2])) else "no")
        return 0
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    d = argv[1]
    names = sorted(f[:-5] for f in os.listdir(d) if f.endswith(".json"))
    runs = {n: load(os.path.join(d, n + ".json")) for n in names}
    lines = []
    rates = [n for n in names if n.startswith("rate-")]
    if rates:
        lines += ["### Sustainable ingest rate", "",
                  "| offered scans/s | acknowledged/s | refused (retried) | late | queue max | "
                  "queue slope /s | ack p50 ms | ack p99 ms | sustainable |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
        for n in sorted(rates, key=lambda n: float(n[5:])):
            j = runs[n]
            r = j["rpcs"].get("IngestScan", {"retried": 0, "p50_ms": 0, "p99_ms": 0})
            lines.append(f"| {j['ingest']['offered_per_s']:g} | {j['ingest']['acked_per_s']:.2f} | "
                         f"{r['retried']} | {j['ingest']['late_offers']} | {j['queue']['max']} | "
                         f"{j['queue']['slope_second_half_per_s']:.3f} | {r['p50_ms']:.0f} | "
                         f"{r['p99_ms']:.0f} | {'yes' if sustainable(j) else 'no'} |")
        lines.append("")
    for n in names:
        j = runs[n]
        if n.startswith("rate-"):
            continue
        lines += [f"### {n}", ""]
        if j.get("tool") != "load_gen":  # the verification after the restart
            lines += [f"acknowledged {j['acknowledged']}, present {j['present']} (integrated "
                      f"{j['integrated']}), missing {j['missing']}, wrong sequence number "
                      f"{j['wrong_seq']}, failed {j['failed']}", ""]
            continue
        lines += rpc_table(j) + ["", summary_line(j), ""]
        if j["unexpected_examples"]:
            lines += ["unexpected: " + "; ".join(j["unexpected_examples"][:5]), ""]
    for f in sorted(os.listdir(d)):
        if not f.endswith(".rss.tsv"):
            continue
        rows = rss_series(os.path.join(d, f))
        n = f[:-8]
        marks = [600, 1200, 1800] if rows and rows[-1][0] > 1200 else [60, 120, 180, 300]
        lines += rss_summary(n, rows, marks)
        ex = os.path.join(d, n + ".exit")
        if os.path.exists(ex):
            lines[-1] += f"; exit code {open(ex).read().strip()}"
        lines.append("")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
