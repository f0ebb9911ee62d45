"""The scenario campaign's progress bar and plots.

Test harness. :class:`ProgressBar` draws on stderr: simulated runs done of all, violations and
collisions so far (by ground truth), elapsed time and ETA; redrawn in place on a terminal,
one line per run elsewhere (a log keeps every line). :func:`write_plots` writes, per filter
mode, the distribution of every run's minimum true clearance with the hard margin marked, and
each run's speed retention against its minimum clearance (matplotlib, Agg: no display).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

__all__ = ["ProgressBar", "write_plots"]

_BAR_WIDTH = 24


def _duration(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    return f"{seconds // 60}m{seconds % 60:02d}s"


class ProgressBar:
    """``bar(done, total, record)``: the campaign's ``progress`` callback (see module)."""

    def __init__(self, stream=None) -> None:
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.perf_counter()
        self.violations = 0
        self.collisions = 0
        self.errors = 0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, done: int, total: int, rec: dict) -> None:
        self.violations += int(bool(rec.get("violation")))
        self.collisions += int(bool(rec.get("collision")))
        self.errors += int("error" in rec)
        elapsed = time.perf_counter() - self.t0
        eta = elapsed / done * (total - done) if done else 0.0
        filled = int(_BAR_WIDTH * done / max(total, 1))
        bar = "#" * filled + "-" * (_BAR_WIDTH - filled)
        last = f"{rec['scenario']}:{rec['seed']}"
        if "error" in rec:
            last += " ERROR"
        elif rec.get("min_clearance_m") is not None:
            last += f" {rec['min_clearance_m']:.3f} m"
        text = (
            f"[{bar}] {done}/{total} runs, {self.violations} violations, {self.collisions} "
            f"collisions{f', {self.errors} errors' if self.errors else ''}, "
            f"{_duration(elapsed)} elapsed, eta {_duration(eta)} (last {last})"
        )
        if self._tty:
            end = "\n" if done == total else ""
            self.stream.write("\r\033[K" + text + end)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def write_plots(records: list[dict], hard_margin_m: float, out_dir: str | Path) -> list[str]:
    """The two plots (see module) into ``out_dir``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ok = [r for r in records if "error" not in r and r.get("min_clearance_m") is not None]
    modes = list(dict.fromkeys(r["mode"] for r in ok))
    written = []

    fig, ax = plt.subplots(figsize=(7, 4))
    for mode in modes:
        clear = [r["min_clearance_m"] for r in ok if r["mode"] == mode]
        ax.hist(clear, bins=40, alpha=0.6, label=f"{mode} ({len(clear)} runs)")
    ax.axvline(hard_margin_m, color="red", linestyle="--", label=f"hard margin {hard_margin_m} m")
    ax.axvline(0.0, color="black", linewidth=0.8, label="contact")
    ax.set_xlabel("minimum true clearance of a run (m)")
    ax.set_ylabel("runs")
    ax.set_title("Clearance distribution (shim ground truth)")
    ax.legend()
    written.append(_save(fig, out / "clearance_distribution.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    for mode in modes:
        rs = [r for r in ok if r["mode"] == mode and r.get("speed_retention") is not None]
        ax.scatter(
            [r["min_clearance_m"] for r in rs],
            [r["speed_retention"] for r in rs],
            s=12,
            alpha=0.7,
            label=mode,
        )
    ax.axvline(hard_margin_m, color="red", linestyle="--", label=f"hard margin {hard_margin_m} m")
    ax.set_xlabel("minimum true clearance of a run (m)")
    ax.set_ylabel("speed retention (flown / commanded)")
    ax.set_title("Retention against clearance, one point a run")
    ax.legend()
    written.append(_save(fig, out / "retention_vs_clearance.png"))
    return written


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)
