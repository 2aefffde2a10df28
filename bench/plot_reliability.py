#!/usr/bin/env python3
"""Reliability diagrams from `semmap eval --json` output (its `reliability` bins).

One PNG per backend with two panels, before and after calibration: per confidence bin the
accuracy (bars) against the diagonal of perfect calibration, the gap to the bin's mean
confidence hatched red, and the share of points in each bin (lower strip). ECE and NLL in the titles.

Usage: bench/plot_reliability.py --runs build/calibration/runs --out docs/img
         [--backends unary.rf,...] [--kind temperature]
Reads RUNS/B.uncalibrated.eval.json and RUNS/B.KIND.eval.json (bench/run_calibration) and
writes OUT/reliability_B.png (dots in B replaced by underscores).
"""
import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

BACKENDS = ["unary.rf", "unary.logistic", "mrf.greedy", "crf.dense", "crf.lbp"]


def panel(ax, hist, e, title):
    bins = e["reliability"]
    width = bins[0]["upper"] - bins[0]["lower"]
    total = max(1, sum(b["count"] for b in bins))
    for b in bins:
        if not b["count"]:
            continue
        ax.bar(b["lower"], b["accuracy"], width=width, align="edge", color="#4c72b0",
               edgecolor="black", linewidth=0.5)
        lo, hi = sorted((b["accuracy"], b["mean_confidence"]))
        ax.bar(b["lower"], hi - lo, bottom=lo, width=width, align="edge", color="none",
               edgecolor="#c44e52", linewidth=0.5, hatch="///")
        ax.plot(b["mean_confidence"], b["accuracy"], "k.", markersize=4)
        hist.bar(b["lower"], b["count"] / total, width=width, align="edge", color="gray")
    ax.plot([0, 1], [0, 1], "k--", linewidth=1)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_ylabel("accuracy")
    ax.set_title("%s\nECE %.4f, NLL %.3f" % (title, e["ece"], e["nll"]), fontsize=9)
    hist.set_xlim(0, 1)
    hist.set_yscale("log")
    hist.set_ylim(1e-6, 1)
    hist.set_xlabel("confidence (largest probability)")
    hist.set_ylabel("share")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", default="build/calibration/runs")
    ap.add_argument("--out", default="docs/img")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--kind", default="temperature")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    for b in a.backends.split(","):
        runs = [os.path.join(a.runs, "%s.uncalibrated.eval.json" % b),
                os.path.join(a.runs, "%s.%s.eval.json" % (b, a.kind))]
        if not all(os.path.exists(r) for r in runs):
            print("skipping %s: missing %s" % (b, " or ".join(runs)))
            continue
        before, after = (json.load(open(r)) for r in runs)
        t = after.get("calibration", {}).get("temperature")
        fig, axes = plt.subplots(2, 2, figsize=(8, 4.8), sharex=True,
                                 gridspec_kw={"height_ratios": [3, 1]})
        panel(axes[0][0], axes[1][0], before, "%s, uncalibrated" % b)
        panel(axes[0][1], axes[1][1], after,
              "%s, %s%s" % (b, a.kind, " (T = %.3f)" % t if t else ""))
        fig.suptitle("Oakland test files, %d points" % after["points"], fontsize=9)
        fig.tight_layout()
        path = os.path.join(a.out, "reliability_%s.png" % b.replace(".", "_"))
        fig.savefig(path, dpi=90)
        plt.close(fig)
        print(path)


if __name__ == "__main__":
    main()
