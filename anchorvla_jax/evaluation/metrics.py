"""Per-episode results -> the paper's numbers: success per task and on average with a 95% interval, the
retry statistics (overall, in success, in failure), latency; the Table 1 layout as text.

Interval: the Wilson score interval at 95% over all trials of a task (episodes x seeds, each trial a
Bernoulli draw); the average over tasks is the pooled rate (every task has the same number of trials) with
the Wilson interval of the pooled trials. Per-seed rates are reported beside it.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from anchorvla_jax.sim import tasks as tasks_lib

Z95 = 1.959963984540054
TASK_TITLES = tasks_lib.TASK_TITLES  # the Table 1 columns, by task name


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes an end is exactly 0 or 1 (the formula leaves rounding residue such as 1e-17 there).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def difference_interval(k1: int, n1: int, k2: int, n2: int, z: float = Z95) -> tuple[float, float]:
    """95% interval of p1 - p2 for two independent binomial rates: Newcombe's hybrid score interval (his method 10,
    Statistics in Medicine 17, 1998), built from the two Wilson intervals; good coverage at small n and rates near
    0 or 1, where the Wald interval fails."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return (d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))


def mcnemar_exact_p(only_first: int, only_second: int) -> float:
    """Two-sided exact McNemar p-value for paired trials: under "no difference" each discordant pair (one policy
    succeeded where the other failed) is a fair coin."""
    n = only_first + only_second
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_first, only_second) + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def paired_comparison(first: Sequence[dict], second: Sequence[dict]) -> dict:
    """Two policies' episodes on the same trials (matched by task, episode id and seed): the difference of their
    average success (first - second) with Newcombe's interval, and the exact McNemar test on the matched pairs."""
    def key(e):
        return (e["task"], e["episode_id"], e["seed"])

    a = {key(e): bool(e["success"]) for e in first}
    b = {key(e): bool(e["success"]) for e in second}
    if a.keys() != b.keys():
        raise ValueError(f"the two results are not on the same trials ({len(a.keys() ^ b.keys())} unmatched)")
    only_first = sum(a[k] and not b[k] for k in a)
    only_second = sum(b[k] and not a[k] for k in a)
    k1, k2, n = sum(a.values()), sum(b.values()), len(a)
    low, high = difference_interval(k1, n, k2, n)
    p = mcnemar_exact_p(only_first, only_second)
    return {"difference": (k1 - k2) / n, "ci95": [low, high], "n": n, "only_first": only_first,
            "only_second": only_second, "mcnemar_p": p, "significant": p < 0.05}


def format_difference(c: dict, first: str, second: str) -> str:
    """One line of a `paired_comparison`."""
    verdict = "significant" if c["significant"] else "not significant"
    return (f"{first} - {second}: {100 * c['difference']:+.1f} points [{100 * c['ci95'][0]:+.1f}, "
            f"{100 * c['ci95'][1]:+.1f}] (Newcombe 95%), n = {c['n']} each; {c['only_first']} trials solved only by "
            f"{first}, {c['only_second']} only by {second}: exact McNemar p = {c['mcnemar_p']:.3g}, {verdict} at 0.05")


def _rate_block(episodes: Sequence[dict]) -> dict:
    n = len(episodes)
    k = int(sum(bool(e["success"]) for e in episodes))
    seeds = sorted({e["seed"] for e in episodes})
    per_seed = {str(s): float(np.mean([e["success"] for e in episodes if e["seed"] == s])) for s in seeds}
    low, high = wilson_interval(k, n)
    return {"success_rate": k / n if n else float("nan"), "ci95": [low, high], "successes": k, "trials": n,
            "per_seed": per_seed, "grasp_rate": float(np.mean([e["grasp"] for e in episodes])) if n else float("nan"),
            "invalid": int(sum(bool(e["invalid"]) for e in episodes))}


def _mean_or_none(values) -> float | None:
    values = list(values)
    return float(np.mean(values)) if values else None


def retry_statistics(episodes: Sequence[dict]) -> dict:
    """Mean retries per episode: overall, in successful episodes, in failed ones (the paper's retry table)."""
    return {
        "overall": _mean_or_none(e["retries"] for e in episodes),
        "in_success": _mean_or_none(e["retries"] for e in episodes if e["success"]),
        "in_failure": _mean_or_none(e["retries"] for e in episodes if not e["success"]),
    }


def summarize(episodes: Sequence[dict]) -> dict:
    names = [n for n in tasks_lib.TASK_NAMES if any(e["task"] == n for e in episodes)]
    per_task = {n: _rate_block([e for e in episodes if e["task"] == n]) for n in names}
    average = _rate_block(list(episodes))
    # The paper's average is the mean of the per-task rates (equal to the pooled rate when every task has
    # the same number of trials, which `rollout` guarantees).
    average["success_rate"] = float(np.mean([per_task[n]["success_rate"] for n in names])) if names else float("nan")
    return {
        "tasks": per_task,
        "average": average,
        "retries": retry_statistics(episodes),
        "invalid_episodes": int(sum(bool(e["invalid"]) for e in episodes)),
        "episodes": len(episodes),
    }


def _pct(x) -> str:
    return "   -  " if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:5.1f}%"


def format_table(summary: dict, label: str) -> str:
    """Table 1's layout (tasks as columns, then Average), one row per result, with the 95% intervals below."""
    names = list(summary["tasks"])
    titles = [TASK_TITLES.get(n, n) for n in names] + ["Average"]
    blocks = [summary["tasks"][n] for n in names] + [summary["average"]]
    width = max(18, max(len(t) for t in titles) + 2)
    label_width = max(12, len(label) + 2)
    lines = ["Simulation success rate (success at the final step)"]
    lines.append("Models".ljust(label_width) + "".join(t.rjust(width) for t in titles))
    lines.append("-" * (label_width + width * len(titles)))
    lines.append(label.ljust(label_width) + "".join(_pct(b["success_rate"]).rjust(width) for b in blocks))
    lines.append("  95% CI".ljust(label_width) + "".join(
        f"[{100 * b['ci95'][0]:.1f}, {100 * b['ci95'][1]:.1f}]".rjust(width) for b in blocks))
    lines.append("  trials".ljust(label_width) + "".join(
        f"{b['successes']}/{b['trials']}".rjust(width) for b in blocks))
    if any(b.get("invalid") for b in blocks):  # ended early by non-finite actions or a blown-up simulation: failures
        lines.append("  invalid".ljust(label_width) + "".join(f"{b['invalid']}/{b['trials']}".rjust(width)
                                                              for b in blocks))
    return "\n".join(lines)


def _num(x) -> str:
    return "-" if x is None else f"{x:.2f}"


def format_retries(summary: dict, label: str) -> str:
    r = summary["retries"]
    head = ["Policy", "Overall Retries", "in Case of Success", "in Case of Failure"]
    widths = [max(12, len(label) + 2), 18, 20, 20]
    lines = ["Number of retries (mean per episode)",
             "".join(h.ljust(w) if i == 0 else h.rjust(w) for i, (h, w) in enumerate(zip(head, widths)))]
    lines.append("-" * sum(widths))
    values = [label, _num(r["overall"]), _num(r["in_success"]), _num(r["in_failure"])]
    lines.append("".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in enumerate(zip(values, widths))))
    return "\n".join(lines)


def format_latency(latency: dict) -> str:
    if not latency or latency.get("mean_s") is None:
        return "policy latency: -"
    return (f"policy latency: {1000 * latency['mean_s']:.2f} ms mean, "
            f"{1000 * latency['median_s']:.2f} ms median per call "
            f"over {latency['calls'] - 1 if latency['calls'] > 1 else latency['calls']} calls "
            f"(first call with compilation {latency['first_call_s']:.2f} s)")
