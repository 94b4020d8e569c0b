"""The headline table of docs/campaign.md, "A tube that holds": robust limits and tracking per controller.

    python examples/campaigns/headline.py TABLE.csv [TABLE.csv ...] [--against p2]

For each table and controller: the runs, the share of runs whose *true* plant left the output limits
(``y_max``/``y_min``, untightened) at any grid sample and the largest excess, the share with an input
beyond its limit, the max |y_d - y| median / 90 % / max, the paired ratio of the max |y_d - y| to
the ``--against`` controller's on the same sample (median and 90 %) and of the RMS error (median), and,
in a campaign under the adversary, the largest ratio of the next true output's distance from the plan's
node 1 to the promised ``beta_1`` and the MPC ticks above 1 (summed). Rows that raised or diverged are
counted separately.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

import rti_tube as rt

ORDER = ("ff", "p2", "p3_fixed_alpha", "p3", "p3_coupled", "p3_tube", "p3_dynamic")


def _num(v: object) -> float:
    return float(v) if v not in (None, "") else float("nan")  # type: ignore[arg-type]


def _count(r: dict[str, object], key: str) -> float:
    v = _num(r.get(key))
    return 0.0 if np.isnan(v) else v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tables", nargs="+")
    ap.add_argument("--against", default="p2")
    args = ap.parse_args()
    print("| table | controller | runs | runs outside the output limits | worst excess | runs beyond u_max | "
          f"max abs(e) p50 / p90 / max | max abs(e) / {args.against}'s, paired p50 / p90 | rms(e) / {args.against}'s, "
          "paired p50 | promise max / broken | diverged / raised |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for table in args.tables:
        rows = rt.studies.read_table(table)
        by: dict[str, list[dict[str, object]]] = defaultdict(list)
        for r in rows:
            by[str(r["controller"])].append(r)
        ref = {int(r["sample"]): _num(r["max_abs_error"]) for r in by.get(args.against, [])
               if r.get("finished") in (True, "True", "true")}
        ref_rms = {int(r["sample"]): _num(r["rms_error"]) for r in by.get(args.against, [])
                   if r.get("finished") in (True, "True", "true")}
        for c in sorted(by, key=lambda k: ORDER.index(k) if k in ORDER else len(ORDER)):
            rs = by[c]
            ok = [r for r in rs if r.get("finished") in (True, "True", "true")]
            bad = len(rs) - len(ok)
            raised = sum(1 for r in rs if r.get("error") not in (None, ""))
            y_out = [r for r in ok if _count(r, "viol_y_max_count") + _count(r, "viol_y_min_count") > 0]
            worst = max([max(_count(r, "viol_y_max_worst"), _count(r, "viol_y_min_worst")) for r in ok] or [0.0])
            u_out = sum(1 for r in ok if _count(r, "viol_input_count") > 0)
            e = np.array([_num(r["max_abs_error"]) for r in ok])
            ratio = np.array([_num(r["max_abs_error"]) / ref[int(r["sample"])] for r in ok
                              if int(r["sample"]) in ref and ref[int(r["sample"])] > 0])
            rms_ratio = np.array([_num(r["rms_error"]) / ref_rms[int(r["sample"])] for r in ok
                                  if int(r["sample"]) in ref_rms and ref_rms[int(r["sample"])] > 0])
            prom = [_num(r.get("tube_promise_max")) for r in ok if r.get("tube_promise_max") not in (None, "")]
            broken = int(sum(_count(r, "tube_promise_broken") for r in ok))
            ptxt = f"{max(prom):.3g} / {broken}" if prom else "-"
            q = (lambda a, p: f"{np.quantile(a, p):.4g}" if a.size else "-")
            print(f"| {Path(table).stem} | {c} | {len(rs)} | {len(y_out)} ({100 * len(y_out) / max(len(ok), 1):.1f} %) | "
                  f"{worst:.3g} | {u_out} | {q(e, 0.5)} / {q(e, 0.9)} / {q(e, 1.0)} | "
                  f"{q(ratio, 0.5)} / {q(ratio, 0.9)} | {q(rms_ratio, 0.5)} | {ptxt} | {bad - raised} / {raised} |")


if __name__ == "__main__":
    main()
