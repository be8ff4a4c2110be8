"""The loss table of an experiment summary, as markdown and as a rich table."""

from __future__ import annotations

from collections.abc import Mapping


def loss_table(summary: Mapping) -> tuple[list[str], list[list[str]]]:
    """Header and rows (one per experiment, test set and model or reference) of the loss table, each
    naming the model's configuration or the reference; a seeds column when the summary has one."""
    seeds = summary.get("seeds", 1)
    head = (
        ["experiment", "test set", "model", "config", "loss"]
        + ([f"loss, {seeds} seeds"] if seeds > 1 else [])
        + ["rms x (m)", "rms y (m)", "rms θ (rad)", "strides", "map error"]
    )
    rows = []
    for exp, e in summary["experiments"].items():
        for ts, models in e["test_sets"].items():
            for model, r in models.items():
                spread = [f"{r['loss_mean']:.3f} ± {r['loss_se']:.3f}" if "loss_mean" in r else ""] if seeds > 1 else []
                rows.append(
                    [exp, ts, model, str(r.get("config", "")), f"{r['loss']:.3f}"]
                    + spread
                    + [
                        f"{r['rms_x']:.4f}",
                        f"{r['rms_y']:.4f}",
                        f"{r['rms_theta']:.4f}",
                        str(r["n_strides"]),
                        f"{r['map_error']:.3f}" if "map_error" in r else "",
                    ]
                )
    return head, rows


def markdown_table(summary: Mapping) -> str:
    """The loss table as GitHub markdown (one row per experiment, test set and model)."""
    head, rows = loss_table(summary)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 4 + "---:|" * (len(head) - 4)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def rich_table(summary: Mapping):
    """The loss table as a `rich.table.Table`."""
    from rich.table import Table

    head, rows = loss_table(summary)
    t = Table(title="Per-stride loss (0 perfect, 2.12 = test-set mean, 3 = random permutation)")
    for i, col in enumerate(head):
        t.add_column(col, justify="left" if i < 4 else "right")
    for r in rows:
        t.add_row(*r)
    return t
