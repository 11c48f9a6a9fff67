"""Paired per-scene difference of Table 5.1's collision rates between two `trace eval` runs.

    python3 tools/paired_rates.py A/tallies51.json B/tallies51.json [ROW]

ROW is a row key such as `none/trace` (the default). Both runs must have evaluated the same
scenes (the same data, `--scenes` and seed). Prints, for the obstacle and agent rates, the
mean of each run over the scenes both have, and the mean per-scene difference B - A with its
standard error.
"""
import json
import math
import sys


def per_scene(path, row, metric):
    with open(path) as f:
        tallies = json.load(f)
    rates = {}
    for scene in tallies["scenes"]:
        cell = scene["rows"].get(row)
        if cell and cell[metric]["n"]:
            rates[scene["index"]] = cell[metric]["sum"] / cell[metric]["n"]
    return rates


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    a, b = sys.argv[1], sys.argv[2]
    row = sys.argv[3] if len(sys.argv) == 4 else "none/trace"
    for metric in ["obstacle", "agent"]:
        x, y = per_scene(a, row, metric), per_scene(b, row, metric)
        scenes = sorted(set(x) & set(y))
        if len(scenes) < 2:
            sys.exit(f"{metric}: fewer than two scenes in both runs' row {row}")
        diffs = [y[k] - x[k] for k in scenes]
        n = len(diffs)
        mean = sum(diffs) / n
        sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
        print(
            f"{metric}: {sum(x[k] for k in scenes) / n:.3f} -> {sum(y[k] for k in scenes) / n:.3f}, "
            f"paired {mean:+.3f} +- {sd / math.sqrt(n):.3f} over {n} scenes"
        )


if __name__ == "__main__":
    main()
