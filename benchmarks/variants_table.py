"""The Table-3-style markdown of issue 19: the three variants' eval.py results on the canonical and the
occlusion-stress tasks, each cell successes / n with the rate and its 95% Wilson interval, then the paired
differences of the averages (Newcombe's interval, exact McNemar test on trials matched by task, episode, seed).

    python benchmarks/variants_table.py WORK_DIR     # WORK_DIR/<variant>/eval_{none,target}.json (sim_small_gpu.sh)
"""

from __future__ import annotations

import argparse
import json
import pathlib

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.evaluation import metrics
from anchorvla_jax.sim import tasks as tasks_lib

VARIANTS = {"vanilla": "VanillaVLA", "anchor": "AnchorVLA", "anchor4d": "AnchorVLA4D"}
STRESS = {"none": "standard", "target": "occlusion (target hidden after the first frame)"}


def cell(block: dict) -> str:
    low, high = block["ci95"]
    rate = 100 * block["success_rate"]
    return f"{block['successes']}/{block['trials']} = {rate:.1f}% [{100 * low:.1f}, {100 * high:.1f}]"


def table(work: pathlib.Path) -> str:
    lines = []
    for occlusion, title in STRESS.items():
        paths = {v: work / v / f"eval_{occlusion}.json" for v in VARIANTS}
        found = {v: p for v, p in paths.items() if p.exists()}
        if not found:
            continue
        results = {v: json.loads(p.read_text()) for v, p in found.items()}
        settings = next(iter(results.values()))["settings"]
        lines += [f"**Tasks: {title}** (canonical episodes 0..{settings['episodes'] - 1} x seeds {settings['seeds']}, "
                  f"{settings['image_size']}px, {settings['backend']} backend)", ""]
        header = ["variant"] + [tasks_lib.TASK_TITLES[n] for n in tasks_lib.TASK_NAMES] + ["average", "grasps"]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for v, r in results.items():
            s = r["summary"]
            row = [VARIANTS[v]] + [cell(s["tasks"][n]) for n in tasks_lib.TASK_NAMES if n in s["tasks"]]
            row += [cell(s["average"]), f"{100 * s['average']['grasp_rate']:.0f}%"]
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
        names = list(results)
        for i in range(len(names)):
            for j in range(i + 1, len(names)):
                a, b = names[j], names[i]
                c = metrics.paired_comparison(results[a]["episodes"], results[b]["episodes"])
                lines.append("* " + metrics.format_difference(c, VARIANTS[a], VARIANTS[b]))
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("work", type=pathlib.Path)
    args = parser.parse_args(argv)
    print(table(args.work))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
