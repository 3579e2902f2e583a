"""Draw docs/bfr_overview.png, the README's picture of where BFR sits in a frozen host.

    .venv/bin/python docs/make_overview.py
"""
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

FROZEN, REPAIR = "#d9e6f2", "#f7c873"


def box(ax, x, y, w, h, text, color, size=9):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02", fc=color, ec="black", lw=1))
    ax.text(x + w / 2, y + h / 2, text, ha="center", va="center", fontsize=size)


def arrow(ax, a, b, style="-|>"):
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle=style, mutation_scale=12, lw=1.2, color="black"))


def main() -> None:
    fig, ax = plt.subplots(figsize=(10, 3.6))
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 3.6)
    ax.axis("off")
    box(ax, 0.1, 2.4, 1.3, 0.7, "camera image\n(corrupted)", "white")
    box(ax, 0.1, 0.5, 1.3, 0.7, "LiDAR points\n(corrupted)", "white")
    box(ax, 1.8, 2.4, 1.5, 0.7, "camera encoder\n+ FPN  (frozen)", FROZEN)
    box(ax, 1.8, 0.5, 1.5, 0.7, "LiDAR encoder\n(frozen)", FROZEN)
    box(ax, 3.7, 2.3, 2.3, 0.9, "BFR-C\nC'_l = C_l + γ_l ⊙ R_l(C_l)", REPAIR, 8)
    box(ax, 3.7, 0.4, 2.3, 0.9, "BFR-L\nB' = B_0 + γ ⊙ Σ_e w_e (B_e − B_0)", REPAIR, 8)
    box(ax, 6.3, 1.3, 1.5, 1.0, "fusion consumer\n(frozen)", FROZEN)
    box(ax, 8.2, 1.3, 1.6, 1.0, "detection head\n(frozen)\n→ 3D boxes", FROZEN)
    arrow(ax, (1.4, 2.75), (1.8, 2.75))
    arrow(ax, (1.4, 0.85), (1.8, 0.85))
    arrow(ax, (3.3, 2.75), (3.7, 2.75))
    arrow(ax, (3.3, 0.85), (3.7, 0.85))
    arrow(ax, (6.0, 2.75), (6.3, 2.0))
    arrow(ax, (6.0, 0.85), (6.3, 1.6))
    arrow(ax, (7.8, 1.8), (8.2, 1.8))
    ax.annotate("", xy=(4.2, 0.4), xytext=(1.0, 0.5),
                arrowprops=dict(arrowstyle="-|>", ls="--", color="0.3", connectionstyle="arc3,rad=0.35"))
    ax.text(2.4, 0.05, "raw points → point / range candidates", fontsize=8, color="0.3", ha="center")
    ax.text(5.0, 3.45, "trainable, γ = 0 at init (exact identity)", fontsize=8, ha="center")
    ax.text(8.0, 3.0, "frozen: weights and BatchNorm statistics never change", fontsize=8, ha="center")
    fig.tight_layout()
    fig.savefig(Path(__file__).with_name("bfr_overview.png"), dpi=130)


if __name__ == "__main__":
    main()
