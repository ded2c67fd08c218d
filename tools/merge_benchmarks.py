"""Several ``hregnet benchmark --json`` reports of one split at different gaps, as one.

    python tools/merge_benchmarks.py REPORT.json ... [--plot-breakdown OUT.png] [--json]

A run of all twelve gaps takes hours on two cores, so it is often run as a few runs of a few
gaps each. This pools them: the recall by gap, by speed and by turn, per drive and overall,
with the mean and standard deviation of RTE / RRE over the successful pairs (pooled exactly
from each report's counts, means and standard deviations; the medians over all pairs cannot
be pooled and are left out), the pairs retried and those that kept a retry's pose. The
reports must share their split and settings and must not share a gap. ``--plot-breakdown``
draws the same panels as ``hregnet benchmark --plot-breakdown`` from the pooled figures.
``--json``: the pooled report only, on stdout.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

# What a report says about how it was measured: reports that differ here are not one run.
SETTINGS = ("root", "weights", "refinement", "coarse_robust_m", "coarse_hypotheses",
            "fine_robust_m", "plane_m", "deskew", "layer1_keypoints", "retry", "precision",
            "device")


def pool_summaries(summaries: list[dict]) -> dict:
    """One registration summary from several of disjoint pairs: counts added, the means and
    (population) standard deviations of RTE and RRE over the successful pairs pooled."""
    pairs = sum(s["pairs"] for s in summaries)
    successful = sum(s["successful"] for s in summaries)
    pooled = {"pairs": pairs, "successful": successful,
              "recall": successful / pairs if pairs else None}
    for name in ("rte", "rre"):
        unit = "m" if name == "rte" else "deg"
        mean_key, std_key = f"{name}_mean_{unit}", f"{name}_std_{unit}"
        counted = [s for s in summaries if s["successful"]]
        if not counted:
            pooled[mean_key] = pooled[std_key] = None
            continue
        mean = sum(s["successful"] * s[mean_key] for s in counted) / successful
        second = sum(s["successful"] * (s[std_key] ** 2 + s[mean_key] ** 2)
                     for s in counted) / successful
        pooled[mean_key], pooled[std_key] = mean, math.sqrt(max(second - mean ** 2, 0.0))
    return pooled


def pool_classes(tables: list[dict]) -> dict:
    """``{class: summary}`` tables of disjoint pairs pooled class by class, in first-seen order."""
    names = list(dict.fromkeys(name for table in tables for name in table))
    return {name: pool_summaries([table[name] for table in tables if name in table])
            for name in names}


def merge(reports: list[dict]) -> dict:
    """The pooled report of benchmark reports of one split and settings at disjoint gaps."""
    if not reports:
        raise ValueError("no reports to merge")
    first = reports[0]
    for report in reports[1:]:
        differing = [key for key in SETTINGS if report.get(key) != first.get(key)]
        if differing:
            raise ValueError(f"the reports differ in {', '.join(differing)}: not one split "
                             "and setting")
    gaps = [gap for report in reports for gap in report["gaps"]]
    repeated = sorted({gap for gap in gaps if gaps.count(gap) > 1})
    if repeated:
        raise ValueError(f"gap(s) {repeated} in more than one report: their pairs would "
                         "count twice")
    overall = pool_summaries([report["overall"] for report in reports])
    for key in ("retried", "kept_moved"):
        overall[key] = sum(report["overall"].get(key, 0) for report in reports)
    by_gap = pool_classes([report["by_gap"] for report in reports])
    return {**{key: first.get(key) for key in SETTINGS},
            "gaps": sorted(gaps), "reports": len(reports),
            "sequences": pool_classes([report["sequences"] for report in reports]),
            "overall": overall,
            "by_gap": dict(sorted(by_gap.items(), key=lambda item: int(item[0]))),
            "by_speed_m_s": pool_classes([report["by_speed_m_s"] for report in reports]),
            "by_turn_deg": pool_classes([report["by_turn_deg"] for report in reports])}


def _percent(summary: dict) -> str:
    return f"{100 * summary['recall']:.2f} %" if summary["recall"] is not None else "-"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("reports", nargs="+", help="hregnet benchmark --json outputs")
    parser.add_argument("--plot-breakdown", help="PNG of recall by gap, speed and turn")
    parser.add_argument("--json", action="store_true", help="the pooled report only, on stdout")
    args = parser.parse_args(argv)
    try:
        reports = []
        for path in args.reports:
            with open(path) as handle:
                reports.append(json.load(handle))
        pooled = merge(reports)
    except (OSError, ValueError, KeyError) as error:
        print(f"merge_benchmarks: {error}", file=sys.stderr)
        return 2
    if args.plot_breakdown:
        from hregnet_core.commands.benchmark import plot_breakdown

        plot_breakdown(args.plot_breakdown, pooled,
                       f"{pooled['root']}: gaps {pooled['gaps'][0]}-{pooled['gaps'][-1]}, "
                       f"{pooled['overall']['pairs']} pairs")
    if args.json:
        print(json.dumps(pooled))
        return 0
    overall = pooled["overall"]
    print(f"{pooled['root']}, gaps {', '.join(map(str, pooled['gaps']))} "
          f"({pooled['reports']} reports): {overall['successful']} of {overall['pairs']} "
          f"({_percent(overall)}), RTE {overall['rte_mean_m']:.3f} +- {overall['rte_std_m']:.3f}"
          f" m, RRE {overall['rre_mean_deg']:.3f} +- {overall['rre_std_deg']:.3f} deg, "
          f"{overall['retried']} retried, {overall['kept_moved']} kept a retry's pose")
    for label, key in (("gap", "by_gap"), ("drive", "sequences")):
        for name, summary in pooled[key].items():
            print(f"  {label} {name}: {summary['successful']} of {summary['pairs']} "
                  f"({_percent(summary)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
