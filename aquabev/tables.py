"""Result tables in the form of the paper's Tables 1-3 (Markdown and LaTeX).

A row is a label and, per metric, the values of its seeds; a cell shows the mean, and
``mean ± s`` with the sample standard deviation (ddof = 1) when there are several seeds.
IoUs and bF1 are shown in percent, Chamfer in metres; the best mean of each column is bold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Column:
    key: str  # metric key in the summaries
    title: str
    scale: float  # 100 for fractions shown in percent
    digits: int
    higher_is_better: bool = True


METRIC_COLUMNS = (
    Column("visible_iou", "Vis.", 100, 1), Column("observed_iou", "Obs.", 100, 1),
    Column("near_iou", "Near", 100, 1), Column("mid_iou", "Mid", 100, 1), Column("far_iou", "Far", 100, 1),
    Column("range_macro", "R Macro", 100, 1), Column("bf1", "bF1@2", 100, 1),
    Column("chamfer_m", "Chamfer", 1, 3, higher_is_better=False),
)
TABLE1_COLUMNS = (
    Column("visible_iou", "Visible", 100, 1), Column("observed_iou", "Observed", 100, 1),
    *METRIC_COLUMNS[2:],
    Column("params_m", "Params (M)", 1, 1, higher_is_better=False),
    Column("inference_ms", "ms/frame", 1, 0, higher_is_better=False),
)
# Table 3: the backbone's published parameter count (timm's full ImageNet model, classifier
# included, as the paper's 25.6 M for ResNet-50) beside the whole BEV model's.
ENCODER_COLUMNS = (
    Column("backbone_params_m", "Params (M)", 1, 1, higher_is_better=False),
    Column("params_m", "Model (M)", 1, 2, higher_is_better=False), Column("val_visible_iou", "Val.", 100, 1),
    Column("visible_iou", "Vis.", 100, 1), Column("near_iou", "Near", 100, 1),
)
# Does the model read the image? Validation scores (what every choice is made on), the spread
# of its logits over frames, and what giving every test frame another scene's image costs.
CHECK_COLUMNS = (
    Column("val_visible_iou", "Val. Vis.", 100, 1), Column("val_observed_iou", "Val. Obs.", 100, 1),
    Column("logit_spread", "Logit spread", 1, 3), Column("shuffle_visible_iou", "Shuffled Vis.", 100, 1),
    Column("shuffle_visible_iou_drop", "Shuffle drop Vis.", 100, 2),
    Column("shuffle_observed_iou_drop", "Shuffle drop Obs.", 100, 2),
)
SEED_COLUMNS = (
    Column("visible_iou", "Vis.", 100, 2), Column("observed_iou", "Obs.", 100, 2),
    Column("val_visible_iou", "Val. Vis.", 100, 2), Column("val_observed_iou", "Val. Obs.", 100, 2),
    Column("logit_spread", "Logit spread", 1, 3), Column("shuffle_visible_iou_drop", "Shuffle drop Vis.", 100, 2),
    Column("shuffle_observed_iou_drop", "Shuffle drop Obs.", 100, 2),
)

Row = tuple[str, dict[str, Sequence[float]]]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation of the finite values (NaN when undefined)."""
    finite = np.array([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if finite.size == 0:
        return math.nan, math.nan
    return float(finite.mean()), float(finite.std(ddof=1)) if finite.size > 1 else math.nan


def _cell(values: Sequence[float], col: Column, best: bool, latex: bool) -> str:
    mean, std = mean_std(values)
    if math.isnan(mean):
        return "–"
    text = f"{mean * col.scale:.{col.digits}f}"
    if not math.isnan(std):
        text += (r" $\pm$ " if latex else " ± ") + f"{std * col.scale:.{col.digits}f}"
    if best:
        text = rf"\textbf{{{text}}}" if latex else f"**{text}**"
    return text


def _best_rows(rows: Sequence[Row], col: Column) -> set[int]:
    means = [mean_std(metrics.get(col.key, []))[0] for _, metrics in rows]
    finite = [m for m in means if not math.isnan(m)]
    if len(finite) < 2:
        return set()
    target = max(finite) if col.higher_is_better else min(finite)
    return {i for i, m in enumerate(means) if m == target}


def results_table(rows: Sequence[Row], columns: Sequence[Column] = METRIC_COLUMNS,
                  caption: str = "AquaBEV results", bold: bool = True, texts: Sequence[Sequence[str]] = (),
                  text_titles: Sequence[str] = ()) -> tuple[str, str]:
    """(Markdown, LaTeX) tables of ``rows``; ``bold`` marks each column's best mean; ``texts``
    (one tuple per row) fill descriptive columns ``text_titles`` between the method and the
    metrics (Table 1's Representation and Geometry)."""
    texts = texts or [()] * len(rows)
    best = {c.key: _best_rows(rows, c) if bold else set() for c in columns}
    arrows = {True: "↑", False: "↓"}
    head = ["Method", *text_titles, *(f"{c.title} {arrows[c.higher_is_better]}" for c in columns)]
    md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    tex_arrows = {True: r"$\uparrow$", False: r"$\downarrow$"}
    tex = [r"\begin{tabular}{@{}l" + "l" * len(text_titles) + "c" * len(columns) + "@{}}", r"\toprule",
           " & ".join([r"\textbf{Method}", *(rf"\textbf{{{t}}}" for t in text_titles),
                       *(rf"\textbf{{{c.title}}} {tex_arrows[c.higher_is_better]}" for c in columns)]) + r" \\",
           r"\midrule"]
    for i, ((label, metrics), text) in enumerate(zip(rows, texts, strict=True)):
        md.append("| " + " | ".join([label, *text, *(_cell(metrics.get(c.key, []), c, i in best[c.key], False)
                                                   for c in columns)]) + " |")
        tex.append(" & ".join([_latex_escape(label), *map(_latex_escape, text),
                               *(_cell(metrics.get(c.key, []), c, i in best[c.key], True)
                                 for c in columns)]) + r" \\")
    tex += [r"\bottomrule", r"\end{tabular}"]
    latex = "\n".join([r"\begin{table}[t]", r"\centering", *tex, rf"\caption{{{_latex_escape(caption)}}}",
                       r"\end{table}"]) + "\n"
    return "\n".join(md) + "\n", latex


def _latex_escape(text: str) -> str:
    for char in ("&", "%", "_", "#"):
        text = text.replace(char, "\\" + char)
    return text.replace("†", r"$^{\dagger}$")
