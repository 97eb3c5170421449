"""ptrl's SAC on Hopper-v5 against the Stable-Baselines3 run behind ../shared/datasets.

Reads the curve.csv of each `train_sac` run (one per seed) and SB3's training curve from
meta.json; prints a markdown table of the mean training return in each 10k-step window (every
seed, their mean ± std, SB3), the summary numbers of the yardstick, and draws the curves.

    python benchmarks/sac_yardstick.py runs/sac-hopper-seed*/curve.csv \\
        --meta ../shared/datasets/meta.json --plot docs/sac-yardstick.png
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ptrl.analysis.curves import best_moving_average, read_curve, window_means


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("curves", nargs="+", type=Path, help="curve.csv of each seed's run")
    ap.add_argument("--meta", type=Path, default=Path("../shared/datasets/meta.json"))
    ap.add_argument("--every", type=int, default=25_000)
    ap.add_argument("--budget", type=int, default=300_000, help="env steps both sides are compared at")
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--ref", action="append", default=[], metavar="LABEL=CSV",
                    help="another run's curve.csv (e.g. SB3 on another seed), shown beside SB3; may be partial")
    args = ap.parse_args()

    ours = [read_curve(p) for p in args.curves]
    sb3 = read_curve(args.meta)
    last = min(int(c[-1, 0]) for c in ours)
    # milestones up to the budget; the last one counts when every run has episodes in its window
    steps = [s for s in range(args.every, args.budget + 1, args.every) if s - 10_000 < last]
    per_seed = np.stack([window_means(c, steps) for c in ours])  # (seeds, milestones)
    ref = window_means(sb3, steps)
    refs = [(label, read_curve(path)) for label, path in (r.split("=", 1) for r in args.ref)]
    extra = [window_means(c, steps) for _, c in refs]
    for (_, c), col in zip(refs, extra):
        col[np.array(steps) - 10_000 >= c[-1, 0]] = np.nan  # past the end of a partial run
    names = [p.parent.name for p in args.curves]
    print("| env steps | " + " | ".join(names) + " | mean ± std | SB3 |" + "".join(f" {lb} |" for lb, _ in refs))
    print("|---" * (len(names) + 3 + len(refs)) + "|")
    for j, s in enumerate(steps):
        cells = " | ".join(f"{v:.0f}" for v in per_seed[:, j])
        more = "".join(" — |" if np.isnan(col[j]) else f" {col[j]:.0f} |" for col in extra)
        print(f"| {s // 1000}k | {cells} | {np.nanmean(per_seed[:, j]):.0f} ± {np.nanstd(per_seed[:, j]):.0f} | {ref[j]:.0f} |{more}")
    until = args.budget
    best = np.array([best_moving_average(c, until=until) for c in ours])
    final = per_seed[:, -1]
    print(f"\nbudget: {until:,} env steps (last episode ends: {[int(c[-1, 0]) for c in ours]})")
    print(f"best 10-episode mean: ours {best.round(0).tolist()} (mean {best.mean():.0f} ± {best.std():.0f}), "
          f"SB3 {best_moving_average(sb3, until=until):.0f}")
    print(f"last-window mean: ours {final.round(0).tolist()} (mean {np.nanmean(final):.0f} ± {np.nanstd(final):.0f}), "
          f"SB3 {ref[-1]:.0f}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fine = list(range(5_000, until + 1, 5_000))
        fig, ax = plt.subplots(figsize=(7, 4))
        for name, c in zip(names, ours):
            ax.plot(np.array(fine) / 1e3, window_means(c, fine), lw=1, alpha=0.7, label=f"ptrl {name}")
        ax.plot(np.array(fine) / 1e3, window_means(sb3, fine), "k", lw=2, label="SB3 seed 0 (yardstick)")
        for label, c in refs:
            mine = [s for s in fine if s - 10_000 < c[-1, 0]]
            ax.plot(np.array(mine) / 1e3, window_means(c, mine), "k--", lw=1.2, label=label)
        ax.set(xlabel="env steps (thousands)", ylabel="training return (10k-step window mean)",
               title="SAC on Hopper-v5: ptrl vs Stable-Baselines3")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
