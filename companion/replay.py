"""``backstop replay LOG``: re-run the safety filter on a decision log and compare.

For each logged step, :func:`replay_log` calls :meth:`SafetyFilter.step` with the logged
state, command, cloud and time, on a filter built from the logged configuration and model
preset, and compares what it decides with what was logged: ``v_safe``, the yaw rate sent,
λ and h_T^Ω within ``atol``, and the reason exactly. The filter is stateful only in the
command still in flight (DESIGN §3.5); after every step the replay tells it what the daemon
logged as sent (the logged decision's command, or a later note-sent record), exactly as the
daemon did, so one difference never cascades into the steps after it.

Steps whose logged reason is ``deadline_missed`` are not compared (the daemon discarded the
filter's answer); steps whose cloud record is missing count as differences.

Cloud indices: the log holds the indexed points in the daemon's tree order. The tree layout
(``companion.core._index_kernels``: a complete implicit-heap k-d tree whose node ranges depend
only on the point count, with tight boxes computed from the points) lets the replay rebuild
the daemon's tree exactly from them (:func:`tree_from_ordered_points`), even where building a
fresh tree would order tied points differently (``reordered_clouds`` counts those clouds;
a test checks the rebuild against ``PointIndex.build``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter, OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion.decision_log import DecisionLogError, LogReader, decision_json

__all__ = ["Difference", "ReplayReport", "replay_log", "replay_main", "tree_from_ordered_points"]

_MAX_CLOUDS = 4  # rebuilt indices kept (a step may still use the previous cloud)


@dataclass(frozen=True)
class Difference:
    """One step where the replay disagreed with the log."""

    step: int  # 0-based index among the file's steps
    now_s: float
    fields: dict  # name -> {"logged": ..., "replayed": ...}

    def to_dict(self) -> dict:
        return {"step": self.step, "now_s": self.now_s, "fields": _json_safe(self.fields)}


@dataclass
class ReplayReport:
    """What a replay found. ``ok`` is True when every compared step matched."""

    path: str
    atol: float
    steps: int = 0
    compared: int = 0
    matches: int = 0
    differences: int = 0
    not_compared: int = 0  # deadline_missed steps
    first_differences: list[Difference] = field(default_factory=list)
    clouds: int = 0
    reordered_clouds: int = 0
    missing_clouds: int = 0
    sent_records: int = 0
    headers: int = 0
    truncated: bool = False
    tail_error: str | None = None
    tail_offset: int | None = None
    interventions: int = 0
    reasons: dict = field(default_factory=dict)
    min_h_m: float | None = None
    min_h_T_m: float | None = None
    first_now_s: float | None = None
    last_now_s: float | None = None
    max_abs_v_safe_error_mps: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.differences == 0

    def to_dict(self) -> dict:
        return {
            "path": self.path,
            "ok": self.ok,
            "atol": self.atol,
            "steps": self.steps,
            "compared": self.compared,
            "matches": self.matches,
            "differences": self.differences,
            "not_compared": self.not_compared,
            "first_differences": [d.to_dict() for d in self.first_differences],
            "clouds": self.clouds,
            "reordered_clouds": self.reordered_clouds,
            "missing_clouds": self.missing_clouds,
            "sent_records": self.sent_records,
            "headers": self.headers,
            "truncated": self.truncated,
            "tail_error": self.tail_error,
            "tail_offset": self.tail_offset,
            "interventions": self.interventions,
            "reasons": dict(self.reasons),
            "min_h_m": self.min_h_m,
            "min_h_T_m": self.min_h_T_m,
            "first_now_s": self.first_now_s,
            "last_now_s": self.last_now_s,
            "max_abs_v_safe_error_mps": self.max_abs_v_safe_error_mps,
            "notes": list(self.notes),
        }

    def format_text(self) -> str:
        lines = [
            f"decision log {self.path}",
            f"  steps {self.steps}: compared {self.compared}, matches {self.matches}, "
            f"differences {self.differences}, not compared {self.not_compared} "
            f"(atol {self.atol:g})",
            f"  clouds {self.clouds} (reordered {self.reordered_clouds}, missing "
            f"{self.missing_clouds}), note-sent records {self.sent_records}",
        ]
        if self.first_now_s is not None and self.last_now_s is not None:
            span = self.last_now_s - self.first_now_s
            lines.append(f"  time {self.first_now_s:.3f} .. {self.last_now_s:.3f} s ({span:.1f} s)")
        lines.append(f"  interventions {self.interventions}; min h {_fmt(self.min_h_m)} m, "
                     f"min h_T {_fmt(self.min_h_T_m)} m")  # fmt: skip
        if self.reasons:
            hist = ", ".join(
                f"{k} {v}" for k, v in sorted(self.reasons.items(), key=lambda i: -i[1])
            )
            lines.append(f"  reasons: {hist}")
        if self.truncated:
            lines.append(f"  truncated at byte {self.tail_offset}: {self.tail_error}")
        for note in self.notes:
            lines.append(f"  note: {note}")
        for d in self.first_differences:
            parts = "; ".join(
                f"{k}: logged {_short(v['logged'])} replayed {_short(v['replayed'])}"
                for k, v in d.fields.items()
            )
            lines.append(f"  DIFF step {d.step} t={d.now_s:.6f}: {parts}")
        lines.append("  result: " + ("OK, no differences" if self.ok else "DIFFERENCES"))
        return "\n".join(lines)


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _short(v: object) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_short(c) for c in v) + "]"
    if isinstance(v, float):
        return f"{v:.9g}"
    return str(v)


def _json_safe(v: object) -> object:
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _close(a: float, b: float, atol: float) -> bool:
    if math.isfinite(a) and math.isfinite(b):
        return abs(a - b) <= atol
    return a == b or (math.isnan(a) and math.isnan(b))


def _intervening(rec: dict) -> bool:
    """``Decision.intervening`` from a logged decision dict."""
    if rec["reason"] == "pass":
        return False
    if rec["reason"] == "no_command":
        return any(abs(a - b) > 1e-9 for a, b in zip(rec["v_safe"], rec["v_des"], strict=True))
    return True


def _compare(logged: dict, decision, atol: float) -> dict:
    diffs: dict = {}
    v_log = [float(c) for c in logged["v_safe"]]
    v_rep = [float(c) for c in decision.v_safe]
    if not all(_close(a, b, atol) for a, b in zip(v_log, v_rep, strict=True)):
        diffs["v_safe"] = {"logged": v_log, "replayed": v_rep}
    for key, value in (
        ("yr_safe", decision.yaw_rate_safe),
        ("lam", decision.lambda_),
        ("hT", decision.h_T_m),
    ):
        if not _close(float(logged[key]), float(value), atol):
            diffs[key] = {"logged": float(logged[key]), "replayed": float(value)}
    if logged["reason"] != decision.reason.value:
        diffs["reason"] = {"logged": logged["reason"], "replayed": decision.reason.value}
    hold_log = logged.get("hold")
    hold_rep = None if decision.hold_position_m is None else decision.hold_position_m.tolist()
    if (hold_log is None) != (hold_rep is None) or (
        hold_log is not None
        and not all(_close(float(a), b, atol) for a, b in zip(hold_log, hold_rep, strict=True))
    ):
        diffs["hold"] = {"logged": hold_log, "replayed": hold_rep}
    return diffs


def tree_from_ordered_points(points: np.ndarray) -> tuple:
    """The k-d tree tuple whose ``tree[0]`` is ``points`` (already in tree order), exactly.

    Node ``i`` owns ``[start, end)``; a node's halves split at ``start + (end - start) // 2``;
    every leaf sits at the depth where ``n <= 2**depth * LEAF_SIZE``; boxes are the tight
    bounds of each node's points (``+inf``/``-inf`` when empty).
    """
    from companion.core._index_kernels import LEAF_SIZE

    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.all(np.isfinite(pts)):
        raise ValueError("cloud points must be a finite (N, 3) array")
    n = pts.shape[0]
    depth = 0
    while n > (1 << depth) * LEAF_SIZE:
        depth += 1
    n_nodes = (1 << (depth + 1)) - 1
    start = np.zeros(n_nodes, dtype=np.int64)
    end = np.zeros(n_nodes, dtype=np.int64)
    end[0] = n
    for level in range(depth):
        parents = np.arange((1 << level) - 1, (1 << (level + 1)) - 1)
        s, e = start[parents], end[parents]
        mid = s + (e - s) // 2
        start[2 * parents + 1], end[2 * parents + 1] = s, mid
        start[2 * parents + 2], end[2 * parents + 2] = mid, e
    bounds = np.empty((n_nodes, 6), dtype=np.float64)
    bounds[:, :3] = np.inf
    bounds[:, 3:] = -np.inf
    first_leaf = (n_nodes - 1) // 2
    leaves = np.arange(first_leaf, n_nodes)
    full = leaves[end[leaves] > start[leaves]]
    if full.size:
        bounds[full, :3] = np.minimum.reduceat(pts, start[full], axis=0)
        bounds[full, 3:] = np.maximum.reduceat(pts, start[full], axis=0)
    for level in range(depth - 1, -1, -1):
        parents = np.arange((1 << level) - 1, (1 << (level + 1)) - 1)
        left, right = bounds[2 * parents + 1], bounds[2 * parents + 2]
        bounds[parents, :3] = np.minimum(left[:, :3], right[:, :3])
        bounds[parents, 3:] = np.maximum(left[:, 3:], right[:, 3:])
    grow = np.zeros((n, 2))  # the points' own growth: with_growth sets it from their ages
    return (pts, bounds, start, end, grow, np.zeros((n_nodes, 2)))


class _Replayer:
    def __init__(self, path: Path, atol: float, max_listed: int) -> None:
        self.report = ReplayReport(path=str(path), atol=float(atol))
        self.atol = float(atol)
        self.max_listed = int(max_listed)
        self.filter = None
        self.clouds: OrderedDict[int, object] = OrderedDict()
        self.reasons: Counter = Counter()

    def header(self, rec: dict) -> None:
        from companion.core import params as _params
        from companion.core.filter_config import FilterConfig
        from companion.core.safety_filter import SafetyFilter

        self.report.headers += 1
        version = rec.get("version")
        if version != 1:
            raise DecisionLogError(f"unsupported decision log version {version!r}")
        config = FilterConfig.from_mapping(rec["filter_config"])
        preset = rec.get("model_preset") or config.model_preset or _params.DEFAULT_PRESET
        model = _params.get_preset(preset)
        logged_params = rec.get("model_params")
        if logged_params is not None and not np.array_equal(
            np.asarray(logged_params, dtype=np.float64), model.as_array()
        ):
            note = f"model preset {preset!r} has changed since the log was written"
            if note not in self.report.notes:
                self.report.notes.append(note)
        self.filter = SafetyFilter(config, model)

    def cloud(self, rec: dict) -> None:
        from companion.core.decision import CloudSnapshot
        from companion.core.spatial_index import PointIndex

        self.report.clouds += 1
        points = rec["points"]
        if not np.array_equal(PointIndex.build(points).points, points):
            self.report.reordered_clouds += 1
        index = PointIndex(tree_from_ordered_points(points), ages_s=rec.get("ages_s"))
        cid = int(rec["cloud_id"])
        self.clouds[cid] = CloudSnapshot(rec["stamp_s"], index, views=rec.get("views"))
        self.clouds.move_to_end(cid)
        while len(self.clouds) > _MAX_CLOUDS:
            self.clouds.popitem(last=False)

    def sent(self, rec: dict) -> None:
        self.report.sent_records += 1
        if self.filter is not None:
            self._note_sent(rec["command"])

    def _note_sent(self, command: object) -> None:
        c = np.asarray(command, dtype=np.float64)
        if np.all(np.isfinite(c)):
            self.filter.note_sent(c)
        else:
            self.filter.reset()

    def step(self, rec: dict) -> None:
        from companion.core.decision import Command, VehicleState

        rep = self.report
        index = rep.steps
        rep.steps += 1
        logged = rec["decision"]
        now = float(rec["now_s"])
        if rep.first_now_s is None:
            rep.first_now_s = now
        rep.last_now_s = now
        self.reasons[logged["reason"]] += 1
        if _intervening(logged):
            rep.interventions += 1
        h = float(logged["h"])
        if math.isfinite(h):
            rep.min_h_m = h if rep.min_h_m is None else min(rep.min_h_m, h)
        h_t = float(logged["hT"])
        if math.isfinite(h_t):
            rep.min_h_T_m = h_t if rep.min_h_T_m is None else min(rep.min_h_T_m, h_t)
        if self.filter is None:
            self._differ(index, now, {"header": {"logged": None, "replayed": "missing"}})
            return
        sent = [*logged["v_safe"], logged["yr_safe"]]
        if logged["reason"] == "deadline_missed":
            rep.not_compared += 1
            self._note_sent(sent)
            return
        cloud = None
        cid = rec["cloud_id"]
        if cid is not None:
            cloud = self.clouds.get(int(cid))
            if cloud is None:
                rep.missing_clouds += 1
                self._differ(index, now, {"cloud": {"logged": int(cid), "replayed": "missing"}})
                self._note_sent(sent)
                return
        s = rec["state"]
        state = None if s is None else VehicleState(s["stamp_s"], s["x"])
        c = rec["command"]
        command = None if c is None else Command(c["stamp_s"], c["v_des"], c["yaw_rate"])
        decision = self.filter.step(state, cloud, command, now)
        rep.compared += 1
        err = max(
            abs(float(a) - float(b))
            for a, b in zip(logged["v_safe"], decision.v_safe, strict=False)
        )
        if math.isfinite(err):
            rep.max_abs_v_safe_error_mps = max(rep.max_abs_v_safe_error_mps, err)
        diffs = _compare(logged, decision, self.atol)
        if diffs:
            self._differ(index, now, diffs)
        else:
            rep.matches += 1
        # What the daemon sent is what it logged: keep the filter's in-flight command in step.
        self._note_sent(sent)

    def _differ(self, index: int, now: float, fields: dict) -> None:
        self.report.differences += 1
        if len(self.report.first_differences) < self.max_listed:
            self.report.first_differences.append(Difference(index, now, fields))


def replay_log(path: str | Path, *, atol: float = 1e-9, max_listed: int = 10) -> ReplayReport:
    """Re-run :meth:`SafetyFilter.step` on every step of the log at ``path``; see module doc.

    Raises :class:`~companion.decision_log.DecisionLogError` or ``OSError`` when the file is
    not a readable decision log (bad magic, unsupported version, bad header).
    """
    if not (atol >= 0.0):
        raise ValueError(f"atol must be >= 0, got {atol!r}")
    path = Path(path)
    replayer = _Replayer(path, atol, max_listed)
    reader = LogReader(path)
    for rec in reader:
        kind = rec["kind"]
        if kind == "header":
            try:
                replayer.header(rec)
            except (KeyError, TypeError, ValueError) as exc:
                if isinstance(exc, DecisionLogError):
                    raise
                raise DecisionLogError(f"{path}: bad header: {exc}") from exc
        elif kind == "cloud":
            replayer.cloud(rec)
        elif kind == "sent":
            replayer.sent(rec)
        elif kind == "step":
            replayer.step(rec)
    rep = replayer.report
    if rep.headers == 0:
        raise DecisionLogError(f"{path}: no header record")
    rep.truncated = reader.tail_error is not None
    rep.tail_error = reader.tail_error
    rep.tail_offset = reader.tail_offset
    rep.reasons = dict(replayer.reasons)
    return rep


def replay_main(argv: Sequence[str] | None = None) -> int:
    """``backstop replay LOG [LOG ...] [--json] [--atol X]``.

    Several files (a rotated set: ``decisions.bdl*``) are replayed one by one; ``--json``
    prints one JSON object per file, one per line. Exit status: 0 no differences, 1
    differences, 2 a log was unreadable (the worst over all files).
    """
    parser = argparse.ArgumentParser(
        prog="backstop replay",
        description="Re-run the safety filter on a decision log and report differences.",
    )
    parser.add_argument(
        "logs", nargs="+", metavar="LOG", help="decision log file(s); rotated files LOG.N too"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object per file")
    parser.add_argument(
        "--atol", type=float, default=1e-9, help="absolute tolerance (m/s, m, 1) [1e-9]"
    )
    parser.add_argument(
        "--max-listed", type=int, default=10, help="differences listed in full [10]"
    )
    parser.add_argument(
        "--dump", action="store_true", help="print every record as a JSON line, no replay"
    )
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    status = 0
    for log_path in args.logs:
        if args.dump:
            status = max(status, _dump(log_path))
            continue
        try:
            report = replay_log(log_path, atol=args.atol, max_listed=args.max_listed)
        except (OSError, DecisionLogError) as exc:
            print(f"backstop replay: cannot read {log_path}: {exc}", file=sys.stderr)
            status = 2
            continue
        except ValueError as exc:  # e.g. a negative --atol
            print(f"backstop replay: {exc}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(_json_safe(report.to_dict()), sort_keys=True))
        else:
            print(report.format_text())
        if not report.ok:
            status = max(status, 1)
    return status


def _dump(path: str) -> int:
    """Every record as one JSON line (points summarised, arrays as lists)."""
    reader = LogReader(path)
    try:
        for rec in reader:
            out = dict(rec)
            if rec["kind"] == "cloud":
                out["n_points"] = int(rec["points"].shape[0])
                del out["points"]
                ages = out.pop("ages_s", None)
                views = out.pop("views", None)
                out["n_views"] = 0 if views is None else len(views)
                out["max_age_s"] = None if ages is None else float(ages.max(initial=0.0))
            elif rec["kind"] == "step":
                if rec["state"] is not None:
                    out["state"] = {**rec["state"], "x": rec["state"]["x"].tolist()}
                if rec["command"] is not None:
                    out["command"] = {**rec["command"], "v_des": rec["command"]["v_des"].tolist()}
                out["decision"] = decision_json(rec["decision"])
            elif rec["kind"] == "sent":
                out["command"] = rec["command"].tolist()
            print(json.dumps(_json_safe(out)))
    except (OSError, DecisionLogError) as exc:
        print(f"backstop replay: cannot read {path}: {exc}", file=sys.stderr)
        return 2
    if reader.tail_error is not None:
        print(f"# truncated at byte {reader.tail_offset}: {reader.tail_error}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(replay_main())
