"""Run metrics: JSONL (one object per log step) + TensorBoard event files + a learning-curve PNG.

    log = MetricsLogger(run_dir)          # appends to run_dir/metrics.jsonl, writes run_dir/tb/
    log.write(step, {"return": 12.0, ...})
    log.close()
    plot_curves(run_dir / "metrics.jsonl", run_dir / "learning_curve.png", keys=[...])

On resume the JSONL is truncated to the rows at or before the restored step, so a run that was
killed between checkpoints does not repeat or interleave steps.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable


def _clean(v):
    try:
        f = float(v)
    except (TypeError, ValueError):
        return v
    return f if math.isfinite(f) else None


class MetricsLogger:
    def __init__(self, run_dir: str | Path, resume_step: int | None = None, tensorboard: bool = True):
        self.dir = Path(run_dir)
        self.path = self.dir / "metrics.jsonl"
        if resume_step is not None and self.path.exists():
            rows = [r for r in read_jsonl(self.path) if r.get("step", 0) <= resume_step]
            tmp = self.path.with_name(self.path.name + ".tmp")
            tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
            tmp.replace(self.path)
        elif resume_step is None and self.path.exists():
            self.path.unlink()
        self.f = self.path.open("a")
        self.tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            self.tb = SummaryWriter(str(self.dir / "tb"), purge_step=resume_step)

    def write(self, step: int, values: dict) -> None:
        row = {"step": int(step), **{k: _clean(v) for k, v in values.items()}}
        self.f.write(json.dumps(row) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, float):
                    self.tb.add_scalar(k, v, int(step))
            self.tb.flush()

    def close(self) -> None:
        self.f.close()
        if self.tb is not None:
            self.tb.close()


def read_jsonl(path: str | Path) -> list[dict]:
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a kill: everything before it is intact
    return rows


def save_figure(fig, png: str | Path, palette: bool = True, **savefig_kw) -> None:
    """Write a matplotlib figure as PNG atomically (a temporary file renamed over the target, so a
    reader never sees half a file) and close it. palette: store it with a 256-colour palette
    (Pillow, which matplotlib requires). Why: a plot's lines, text and colormaps fit in 256 colours
    with no visible change at a third of the RGBA file's size, and every committed figure travels
    with each GPU call (the device tool's 64 MiB limit); rendered frames (the filmstrip) pass
    palette=False."""
    import matplotlib.pyplot as plt

    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(png.stem + ".tmp.png")
    fig.savefig(tmp, **{"dpi": 110, **savefig_kw})
    plt.close(fig)
    if palette:
        from PIL import Image

        with Image.open(tmp) as im:
            img = im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        img.save(tmp, optimize=True)
    tmp.replace(png)


def plot_curves(jsonl: str | Path, png: str | Path, keys: Iterable[str], x: str = "env_steps",
                title: str = "") -> None:
    """One panel per key against `x`; writes atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(jsonl)
    keys = [k for k in keys if any(r.get(k) is not None for r in rows)]
    if not rows or not keys:
        return
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 2.2 * len(keys)), sharex=True, squeeze=False)
    for ax, k in zip(axes[:, 0], keys):
        pts = [(r.get(x, r["step"]), r[k]) for r in rows if r.get(k) is not None]
        ax.plot([p[0] for p in pts], [p[1] for p in pts], lw=1.5)
        ax.set_ylabel(k, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(x)
    if title:
        axes[0, 0].set_title(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, png)
