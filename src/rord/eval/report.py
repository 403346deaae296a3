"""Tables (markdown) and plots (matplotlib, Agg backend) for the evaluation results."""

from __future__ import annotations

import io
from pathlib import Path

from rord.conf import atomic_write_bytes

PAPER_THRESHOLDS = (6, 8, 10)  # the columns of the RoRD paper's HPatches table
DETAIL_THRESHOLDS = (1, 3, 5, 10)


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _at(res: dict, curve: list | None, t: int):
    if curve is None or t not in res["thresholds"]:
        return None
    return curve[res["thresholds"].index(t)]


def _table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def hpatches_markdown(results: dict, datasets: list[str]) -> str:
    """The paper's layout (MMA at 6/8/10 px per dataset, then their average) and details."""
    head = ["Method"]
    for d in datasets:
        head += [f"{d.capitalize()} {t}px" for t in PAPER_THRESHOLDS]
    if len(datasets) > 1:
        head += [f"Average {t}px" for t in PAPER_THRESHOLDS]
    rows = []
    for method, per in results.items():
        row: list = [method]
        vals = {t: [] for t in PAPER_THRESHOLDS}
        for d in datasets:
            r = per[d]
            for t in PAPER_THRESHOLDS:
                v = _at(r, r["mma"]["overall"], t)
                row.append(v)
                vals[t].append(v)
        if len(datasets) > 1:
            for t in PAPER_THRESHOLDS:
                ok = [v for v in vals[t] if v is not None]
                row.append(sum(ok) / len(ok) if len(ok) == len(vals[t]) else None)
        rows.append(row)
    text = "## HPatches mean matching accuracy (overall)\n\n" + _table(head, rows)

    head = ["Method", "Backend", "Dataset", "Split", "Pairs"]
    head += [f"MMA@{t}" for t in DETAIL_THRESHOLDS] + ["#features", "#matches"]
    ransac = any("homography_accuracy" in r for per in results.values() for r in per.values())
    if ransac:
        head += [f"H-acc@{t}" for t in (1, 3, 5)]
    rows = []
    for method, per in results.items():
        for d in datasets:
            r = per[d]
            for split in ("overall", "i", "v"):
                if not r["num_pairs"][split]:
                    continue
                row = [method, r.get("backend", ""), d, split, r["num_pairs"][split]]
                row += [_at(r, r["mma"][split], t) for t in DETAIL_THRESHOLDS]
                nf = f"{r['num_features']:.1f}" if split == "overall" else None
                row += [nf, f"{r['num_matches'][split]:.1f}"]
                if ransac:
                    ha = r.get("homography_accuracy", {}).get(split)
                    row += [_at(r, ha, t) for t in (1, 3, 5)]
                rows.append(row)
    text += "\n## Details (i = illumination, v = viewpoint)\n\n" + _table(head, rows)
    return text


def _figure():
    # imported here on purpose: pyplot picks a GUI backend at import, so the headless Agg
    # backend must be chosen first, and only when a plot is drawn (not for every importer)
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def plot_mma(results: dict, path: str | Path, title: str = "HPatches") -> None:
    """MMA vs threshold, panels overall / illumination / viewpoint, one line per method."""
    plt = _figure()
    panels = [("overall", "Overall"), ("i", "Illumination"), ("v", "Viewpoint")]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for ax, (split, name) in zip(axes, panels):
        drawn = False
        for method, r in results.items():
            curve = r["mma"].get(split)
            if curve is None:
                continue
            b = r.get("backend", method)
            name_ = f"{method} ({b} fallback)" if b in ("sift", "orb") and b != method else method
            ax.plot(r["thresholds"], curve, marker="o", ms=3, lw=2, label=name_)
            drawn = True
        n = next((r["num_pairs"][split] for r in results.values()), 0)
        ax.set_title(f"{name} ({n} pairs)" if drawn else f"{name} (no pairs)")
        ax.set_xlabel("threshold [px]")
        ax.set_xlim(1, 10)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("MMA")
    axes[0].legend(loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    _save(fig, plt, path)


def _save(fig, plt, path: str | Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def pose_markdown(rows: list[dict]) -> str:
    """One line per (sequence, method, rotated?) run of the pose benchmark.

    Means and medians are over the pairs that produced a pose; 'R ≤ 5°' counts a failure as wrong.
    """
    head = ["Sequence", "Method", "Backend", "Mode", "180° rot.", "Pairs", "Failed",
            "R err mean [°]", "R err median [°]", "t err mean", "t err median", "t unit",
            "R ≤ 5° (all pairs)", "hard pairs R err mean [°]"]  # fmt: skip
    out = []
    for r in rows:
        s = r["summary"]
        out.append([
            r["sequence"], r["method"], r.get("backend", ""), r["mode"],
            "yes" if r["rotate180"] else "no", s["pairs"], s["failed"],
            s["rotation_error_mean"], s["rotation_error_median"],
            s["translation_error_mean"], s["translation_error_median"], s["translation_unit"],
            s["rotation_within_5deg"], s.get("rotated_pairs", {}).get("rotation_error_mean"),
        ])  # fmt: skip
    return "## Relative pose\n\n" + _table(head, out)


def vpr_markdown(rows: list[dict]) -> str:
    head = ["Method", "Backend", "Query", "Database", "IPM", "Queries", "Correct", "Recall",
            "Upper bound", "Mean candidates", "Mean best inliers"]  # fmt: skip
    out = [
        [r["method"], r.get("backend", ""), r["query_camera"], r["database_camera"],
         "yes" if r["ipm"] else "no", r["queries"], r["correct"], r["recall"],
         r["recall_upper_bound"], r["mean_candidates"], r["mean_best_inliers"]]
        for r in rows
    ]  # fmt: skip
    return "## Place recognition (front vs rear)\n\n" + _table(head, out)
