"""Reads planner_bench's JSON lines on stdin; prints medians per planner and mode, and ratios."""
import json
import statistics
import sys


def med(xs):
    xs = [x for x in xs if x >= 0]
    return statistics.median(xs) if xs else float("nan")


def main():
    rows = [json.loads(line) for line in sys.stdin if line.startswith("{")]
    if not rows:
        return
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    print("| planner | mode | exact | first solution (s) | within 5 % of best (s) | best cost |"
          " length (m) | validity checks/s | prepare (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    agg = {}
    for p in planners:
        for m in ("classes", "plain"):
            rs = [r for r in rows if r["planner"] == p and r["mode"] == m]
            if not rs:
                continue
            a = {
                "first": med([r["first_s"] for r in rs]),
                "within5": med([r["within5_s"] for r in rs]),
                "cost": med([r["best_cost"] for r in rs]),
                "length": med([r["length"] for r in rs]),
                "cps": med([r["checks_per_s"] for r in rs]),
                "prep": med([r["prepare_s"] for r in rs]),
                "exact": sum(r["status"] == "exact" for r in rs),
                "n": len(rs),
            }
            agg[(p, m)] = a
            print("| %s | %s | %d/%d | %.3f | %.3f | %.2f | %.2f | %.0f | %.3f |" % (
                p, m, a["exact"], a["n"], a["first"], a["within5"], a["cost"], a["length"],
                a["cps"], a["prep"]))
    print()
    print("| planner | first solution, classes / plain | validity checks/s, classes / plain |")
    print("|---|---|---|")
    for p in planners:
        if (p, "classes") in agg and (p, "plain") in agg:
            c, q = agg[(p, "classes")], agg[(p, "plain")]
            print("| %s | %.2f | %.2f |" % (p, c["first"] / q["first"], c["cps"] / q["cps"]))


if __name__ == "__main__":
    main()
