"""Speed against accuracy of the flow network's width and test-time flips: out-of-fold centroid F1 and AP@0.5
(CV folds 0 and 3 of usiigaci-train, 17 images, flips.py) against 1024 x 1024 inference time (speed.py).

    python chart.py speed_1024.csv flips.csv width_flips.png   (also writes width_flips.csv)
"""
import sys
import pandas as pd
from matplotlib.figure import Figure


def speed_accuracy_figure(table: pd.DataFrame) -> Figure:
    """Two panels (F1, AP@0.5) of one point per (model, flips): x the median wall time, y the mean score."""
    fig = Figure(figsize=(9, 3.8), layout="constrained")
    for ax, column, name in zip(fig.subplots(1, 2), ("centroid_f1", "ap50"), ("centroid F1", "AP@0.5")):
        for (model, group), marker in zip(table.groupby("model", sort=False), "os^D"):
            group = group.sort_values("wall_s_median")
            ax.plot(group["wall_s_median"], group[column], marker=marker, label=model)
            for k, (_, row) in enumerate(group.iterrows()):   # labels above and below in turn: no overlap
                ax.annotate(f"{int(row['flips'])} flips", (row["wall_s_median"], row[column]),
                            textcoords="offset points", xytext=(4, 5 if k % 2 else -11), fontsize=7)
        ax.set_xlabel("1024 × 1024 inference, median wall time (s)")
        ax.set_ylabel(f"out-of-fold {name} (folds 0 + 3)")
        ax.axvline(2.0, color="0.6", lw=0.8, ls="--")
        ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle("Flow network: width and test-time flips (usiigaci-train CV; 2 s budget dashed)", fontsize=10)
    return fig


if __name__ == "__main__":
    speed, flips, out = pd.read_csv(sys.argv[1]), pd.read_csv(sys.argv[2]), sys.argv[3]
    scores = flips.groupby(["model", "flips"], sort=False)[["centroid_f1", "ap50"]].mean().reset_index()
    table = scores.merge(speed[["model", "flips", "wall_s_median"]], on=["model", "flips"])
    table.round(4).to_csv(out.removesuffix(".png") + ".csv", index=False)
    speed_accuracy_figure(table).savefig(out, dpi=150)
