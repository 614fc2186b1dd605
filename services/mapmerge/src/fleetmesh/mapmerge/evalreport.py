"""Tables and plots of an evaluation run (rows as written by :mod:`fleetmesh.mapmerge.evaluate`).

:func:`summary_markdown` renders the headline (ours against both baselines, sweep by sweep),
success by overlap, per-detector detail, per-map detail and our failures; :func:`plots` writes
PNG charts with matplotlib, imported lazily (it is a development dependency only).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["OVERLAP_BINS", "group_stats", "plots", "summary_markdown"]

#: Overlap bins of the explored-map tables: [lo, hi).
OVERLAP_BINS: tuple[tuple[float, float], ...] = ((0.0, 0.2), (0.2, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 1.01))

BASELINES = {
    "report": "report stitcher",
    "mexplore": "m-explore (c=1.0)",
    "mexplore-c0.3": "m-explore (c=0.3)",
}


def _f(r: dict, key: str) -> float:
    v = r.get(key, "")
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _i(r: dict, key: str) -> int:
    return int(float(r.get(key, 0) or 0))


def group_stats(rows: Iterable[dict]) -> dict[str, float]:
    """Aggregate rows of one (sweep, method, detector): counts, rates and medians."""
    rows = list(rows)
    n = len(rows)
    succ = sum(_i(r, "success") for r in rows)
    wrong = sum(_i(r, "wrong") for r in rows)
    accepted = sum(_i(r, "accepted") for r in rows)
    rejected_ok = sum(1 for r in rows if not _i(r, "accepted") and _i(r, "correct"))

    def med(key: str, only: Iterable[dict] | None = None) -> float:
        vals = [_f(r, key) for r in (rows if only is None else only)]
        vals = [v for v in vals if math.isfinite(v)]
        return float(np.median(vals)) if vals else math.nan

    good = [r for r in rows if _i(r, "success")]
    return {
        "n": n,
        "success": succ,
        "rate": succ / n if n else math.nan,
        "wrong": wrong,
        "not_merged": n - accepted,
        "rejected_correct": rejected_ok,
        "err": med("mean_err", good),
        "matches": med("matches"),
        "inliers": med("inliers"),
        "us_per_kp": med("us_per_kp"),
        "seconds": med("seconds"),
        "keypoints": med("kp_b"),
    }


def _by(rows: Iterable[dict], *keys: str) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        out[tuple(r[k] for k in keys)].append(r)
    return out


def _pct(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{100 * x:.0f}%"


def _num(x: float, fmt: str = ".1f") -> str:
    return "-" if not math.isfinite(x) else format(x, fmt)


def _best(groups: dict[tuple, list[dict]], sweep: str, method: str) -> tuple[str, dict] | None:
    """The detector with the highest success rate (then fewest wrong) for sweep/method."""
    cands = [(k[2], group_stats(v)) for k, v in groups.items() if k[0] == sweep and k[1] == method]
    if not cands:
        return None
    return max(cands, key=lambda c: (c[1]["rate"], -c[1]["wrong"], -c[1]["seconds"]))


def best_detector(rows: Sequence[dict], sweep: str = "explored-random") -> str | None:
    """Our detector with the best success rate on ``sweep`` (fewest wrong, then fastest)."""
    g = _by(rows, "sweep", "method", "detector")
    b = _best(g, sweep, "ours")
    return b[0] if b else None


def _runs(methods: Sequence[str], default_detector: str) -> list[tuple[str, str]]:
    """(method, detector) columns: ours and the report's stitcher with the default detector,
    m-explore with AKAZE."""
    return [(m, default_detector if m in ("ours", "report") else "akaze") for m in methods]


def _kind_table(rows: Sequence[dict], methods: Sequence[str], default_detector: str) -> list[str]:
    """Success and wrong merges per building kind, on the explored pairs with >= 30 % overlap,
    the low-overlap pairs and the rotation and scale sweeps."""
    if not any(r.get("building") for r in rows):
        return []
    groups = (
        (
            "explored, overlap >= 30%",
            lambda r: r["kind"] == "explored" and "random" in r["sweep"] and _f(r, "overlap") >= 0.3,
        ),
        (
            "explored, overlap < 20%",
            lambda r: (
                r["kind"] == "explored"
                and _f(r, "overlap") < 0.2
                and r["sweep"] in ("explored-random", "explored-random-free", "explored-low")
            ),
        ),
        ("rotation sweeps", lambda r: r["sweep"].endswith("-rotation")),
        ("scale sweeps", lambda r: r["sweep"].endswith("-scale")),
    )
    runs = _runs(methods, default_detector)
    out = [
        "## Per building kind",
        "",
        "Success (wrong merges) per kind of building; each cell: success rate, n, wrong.",
        "",
    ]
    head = ["building", "cases in"] + [
        f"{BASELINES.get(m, m)} ({d})" if m != "ours" else f"ours ({d})" for m, d in runs
    ]
    for title, pick in groups:
        sub = [r for r in rows if pick(r)]
        if not sub:
            continue
        out += [f"### {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for kind in sorted({r.get("building", "") for r in sub}):
            cells = [kind or "-", title]
            for m, d in runs:
                st = group_stats(
                    [r for r in sub if r.get("building", "") == kind and r["method"] == m and r["detector"] == d]
                )
                cells.append(f"{_pct(st['rate'])} of {st['n']}, {st['wrong']} wrong" if st["n"] else "-")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return out


def _time_table(rows: Sequence[dict], methods: Sequence[str], default_detector: str) -> list[str]:
    """Median and 90th-percentile seconds per pair, per method, on the explored sweeps and on all
    (same run, same cases, one OpenCV thread per worker)."""
    runs = _runs(methods, default_detector)
    out = [
        "## Time per pair",
        "",
        "Seconds per pair (median / 90th percentile), measured in the same run on the same cases "
        "with one OpenCV thread per worker process (each method's own call: detection, matching, "
        "estimation and verification; no process start-up).",
        "",
        "| cases | " + " | ".join(f"{m} ({d})" for m, d in runs) + " |",
        "|---|" + "---|" * len(runs),
    ]
    for title, pick in (("explored", lambda r: r["kind"] == "explored"), ("all", lambda r: True)):
        cells = [title]
        for m, d in runs:
            t = [_f(r, "seconds") for r in rows if pick(r) and r["method"] == m and r["detector"] == d]
            t = [x for x in t if math.isfinite(x)]
            cells.append(f"{np.median(t):.2f} / {np.percentile(t, 90):.2f} (n={len(t)})" if t else "-")
        out.append("| " + " | ".join(cells) + " |")
    out.append("")
    return out


def summary_markdown(rows: Sequence[dict], sweeps: Sequence[str], default_detector: str, description: str = "") -> str:
    """The evaluation summary as markdown."""
    g = _by(rows, "sweep", "method", "detector")
    methods = sorted({r["method"] for r in rows}, key=lambda m: (m != "ours", m))
    present = [s for s in sweeps if any(k[0] == s for k in g)]
    out = ["# Map merging evaluation", ""]
    if description:
        out += [description, ""]

    # headline
    out += ["## Success rate per sweep: ours against the baselines", ""]
    head = ["sweep", "cases"]
    if "ours" in methods:
        head += [f"ours ({default_detector})", "ours, best detector"]
    head += [BASELINES[m] + ", best detector" if m == "report" else BASELINES[m] for m in methods if m != "ours"]
    if "ours" in methods:
        head += [
            "ours / best baseline",
            f"wrong accepted: ours ({default_detector}) / ours (all detectors) / baselines",
        ]
    out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in present:
        n = max(len(v) for k, v in g.items() if k[0] == s)
        cells = [s, str(n)]
        ours_rate = math.nan
        if "ours" in methods:
            d = group_stats(g.get((s, "ours", default_detector), []))
            b = _best(g, s, "ours")
            ours_rate = b[1]["rate"] if b else math.nan
            cells += [_pct(d["rate"]), f"{_pct(ours_rate)} ({b[0]})" if b else "-"]
        base_best = math.nan
        for m in methods:
            if m == "ours":
                continue
            b = _best(g, s, m)
            if b is None:
                cells.append("-")
                continue
            base_best = b[1]["rate"] if not math.isfinite(base_best) else max(base_best, b[1]["rate"])
            cells.append(f"{_pct(b[1]['rate'])} ({b[0]})" if m == "report" else _pct(b[1]["rate"]))
        if "ours" in methods:
            ratio = "-" if not (math.isfinite(base_best) and base_best > 0) else f"{ours_rate / base_best:.1f}x"
            if math.isfinite(base_best) and base_best == 0 and ours_rate > 0:
                ratio = "inf"
            w_def = sum(_i(r, "wrong") for r in g.get((s, "ours", default_detector), []))
            w_all = sum(_i(r, "wrong") for k, v in g.items() if k[:2] == (s, "ours") for r in v)
            w_base = sum(_i(r, "wrong") for k, v in g.items() if k[0] == s and k[1] != "ours" for r in v)
            cells += [ratio, f"{w_def} / {w_all} / {w_base}"]
        out.append("| " + " | ".join(cells) + " |")
    out.append("")

    # per detector, compactly
    detectors = sorted({r["detector"] for r in rows if r["method"] in ("ours", "report")})
    if detectors:
        out += [
            "## Per detector",
            "",
            "Success of ours (and of the report's stitcher) per sweep; detection cost per "
            "keypoint measured on the raw map image (the report's measure), median over all "
            "cases; our median time per pair.",
            "",
        ]
        head = ["detector", *present, "detect us/kp", "ours median s/pair"]
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for d in detectors:
            cells = [d]
            for s in present:
                o = group_stats(g.get((s, "ours", d), []))
                rp = group_stats(g.get((s, "report", d), []))
                cells.append(f"{_pct(o['rate'])} ({_pct(rp['rate'])})")
            rep = [r for k, v in g.items() if k[1] == "report" and k[2] == d for r in v]
            mine = [r for k, v in g.items() if k[1] == "ours" and k[2] == d for r in v]
            cells += [_num(group_stats(rep)["us_per_kp"], ".1f"), _num(group_stats(mine)["seconds"], ".2f")]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")

    # by overlap, on the random sweeps
    for s in present:
        if "random" not in s:
            continue
        srows = [r for r in rows if r["sweep"] == s]
        ov = sorted({(r["case_id"], _f(r, "overlap")) for r in srows})
        med = float(np.median([o for _, o in ov])) if ov else math.nan
        out += [f"### {s}: success by overlap (median overlap {_pct(med)})", ""]
        head = ["method", "detector"] + [f"{lo:.0%}-{min(hi, 1):.0%} (n)" for lo, hi in OVERLAP_BINS]
        head.append(">= 30%")
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for (sw, m, d), v in sorted(g.items(), key=lambda kv: (kv[0][1] != "ours", kv[0])):
            if sw != s:
                continue
            cells = [m, d]
            for lo, hi in OVERLAP_BINS:
                sub = [r for r in v if lo <= _f(r, "overlap") < hi]
                st = group_stats(sub)
                cells.append(f"{_pct(st['rate'])} ({st['n']})")
            above = group_stats([r for r in v if _f(r, "overlap") >= 0.3])
            cells.append(f"{_pct(above['rate'])} ({above['n']})")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")

    out += _kind_table(rows, methods, default_detector)
    out += _time_table(rows, methods, default_detector)

    # per sweep detail
    out += ["## Detail per sweep, method and detector", ""]
    head = [
        "method",
        "detector",
        "n",
        "success",
        "wrong",
        "not merged",
        "rejected but correct",
        "median err px",
        "median matches",
        "median inliers",
        "keypoints (b)",
        "detect us/kp",
        "median s",
    ]
    for s in present:
        out += [f"### {s}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for (sw, m, d), v in sorted(g.items(), key=lambda kv: (kv[0][1] != "ours", kv[0])):
            if sw != s:
                continue
            st = group_stats(v)
            out.append(
                "| "
                + " | ".join(
                    [
                        m,
                        d,
                        str(st["n"]),
                        _pct(st["rate"]),
                        str(st["wrong"]),
                        str(st["not_merged"]),
                        str(st["rejected_correct"]),
                        _num(st["err"], ".2f"),
                        _num(st["matches"], ".0f"),
                        _num(st["inliers"], ".0f"),
                        _num(st["keypoints"], ".0f"),
                        _num(st["us_per_kp"], ".1f"),
                        _num(st["seconds"], ".2f"),
                    ]
                )
                + " |"
            )
        out.append("")

    # per map
    if "ours" in methods:
        out += [f"## Per map: ours ({default_detector}) success, best baseline in brackets", ""]
        maps = sorted({r["map"] for r in rows})
        out += ["| map | " + " | ".join(present) + " |", "|---|" + "---|" * len(present)]
        gm = _by(rows, "map", "sweep", "method", "detector")
        for mp_ in maps:
            cells = [mp_]
            for s in present:
                ours = gm.get((mp_, s, "ours", default_detector), [])
                if not ours:
                    cells.append("-")
                    continue
                st = group_stats(ours)
                base = max(
                    (group_stats(v)["rate"] for k, v in gm.items() if k[0] == mp_ and k[1] == s and k[2] != "ours"),
                    default=math.nan,
                )
                cells.append(f"{st['success']}/{st['n']} ({_pct(base)})")
            out.append("| " + " | ".join(cells) + " |")
        out.append("")

        fails = [
            r for r in rows if r["method"] == "ours" and r["detector"] == default_detector and not _i(r, "success")
        ]
        out += [f"## Our failures ({default_detector}): {len(fails)}", ""]
        if fails:
            out += [
                "| case | overlap | accepted | mean/max err px | matches | inliers | reason |",
                "|---|---|---|---|---|---|---|",
            ]
            for r in fails[:60]:
                out.append(
                    f"| {r['case_id']} | {_pct(_f(r, 'overlap'))} | {r['accepted']} | "
                    f"{_num(_f(r, 'mean_err'))}/{_num(_f(r, 'max_err'))} | "
                    f"{r['matches']} | {r['inliers']} | {str(r['reason'])[:80]} |"
                )
            if len(fails) > 60:
                out.append(f"| ... {len(fails) - 60} more in results.csv | | | | | | |")
            out.append("")
        best = best_detector(rows)
        if best:
            out += [f"Best detector on explored-random by these numbers: **{best}**.", ""]
    return "\n".join(out)


def _series(rows: Sequence[dict], sweep: str, xkey: str) -> dict[tuple[str, str], tuple]:
    g = _by([r for r in rows if r["sweep"] == sweep], "method", "detector")
    out = {}
    for key, v in g.items():
        xs = sorted({_f(r, xkey) for r in v})
        ys = [group_stats([r for r in v if _f(r, xkey) == x])["rate"] for x in xs]
        out[key] = (xs, ys)
    return out


def plots(rows: Sequence[dict], out_dir: Path) -> list[Path]:
    """Success-rate charts (PNG) into ``out_dir``; returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    sweeps = list(dict.fromkeys(r["sweep"] for r in rows))  # run order: explored first
    style = {"ours": "-", "report": "--", "mexplore": ":", "mexplore-c0.3": "-."}
    colours = {"akaze": "C0", "brisk": "C1", "kaze": "C2", "orb": "C3", "sift": "C4"}

    def look(m: str, d: str) -> dict:
        colour = {"mexplore": "black", "mexplore-c0.3": "grey"}.get(m, colours.get(d, "C5"))
        return {
            "color": colour,
            "linestyle": style.get(m, "-"),
            "marker": "o",
            "ms": 3,
            "lw": 2.4 if m == "ours" else 1.1,
            "label": f"{m} {d}",
        }

    for xkey, tag, label in (("rotation_deg", "rotation", "rotation (deg)"), ("scale", "scale", "scale (x)")):
        chosen = [s for s in sweeps if s.endswith(f"-{tag}")]
        if not chosen:
            continue
        fig, axes = plt.subplots(1, len(chosen), figsize=(6.5 * len(chosen), 4.5), squeeze=False)
        for ax, s in zip(axes[0], chosen, strict=True):
            for (m, d), (xs, ys) in sorted(_series(rows, s, xkey).items()):
                ax.plot(xs, [100 * y for y in ys], **look(m, d))
            ax.set_title(s)
            ax.set_xlabel(label)
            ax.set_ylabel("success (%)")
            ax.set_ylim(-3, 103)
            ax.grid(alpha=0.3)
        axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        fig.tight_layout()
        path = out_dir / f"success_{tag}.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    randoms = [s for s in sweeps if "random" in s]
    if randoms:
        fig, axes = plt.subplots(1, len(randoms), figsize=(6.5 * len(randoms), 4.5), squeeze=False)
        for ax, s in zip(axes[0], randoms, strict=True):
            g = _by([r for r in rows if r["sweep"] == s], "method", "detector")
            centres = [(lo + min(hi, 1.0)) / 2 for lo, hi in OVERLAP_BINS]
            for (m, d), v in sorted(g.items()):
                ys = [group_stats([r for r in v if lo <= _f(r, "overlap") < hi])["rate"] for lo, hi in OVERLAP_BINS]
                ax.plot(centres, [100 * y for y in ys], **look(m, d))
            ax.set_title(f"{s}: success by overlap")
            ax.set_xlabel("overlap (shared known / smaller map)")
            ax.set_ylabel("success (%)")
            ax.set_ylim(-3, 103)
            ax.grid(alpha=0.3)
        axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        fig.tight_layout()
        path = out_dir / "success_overlap.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    # headline bars: success per sweep, ours best vs each baseline best
    g = _by(rows, "sweep", "method", "detector")
    methods = sorted({r["method"] for r in rows}, key=lambda m: (m != "ours", m))
    if sweeps:
        fig, ax = plt.subplots(figsize=(max(6, 1.6 * len(sweeps)), 4.5))
        width = 0.8 / max(1, len(methods))
        for j, m in enumerate(methods):
            vals = []
            for s in sweeps:
                b = _best(g, s, m)
                vals.append(100 * b[1]["rate"] if b else 0.0)
            ax.bar(np.arange(len(sweeps)) + j * width, vals, width, label=f"{m} (best detector)")
        ax.set_xticks(np.arange(len(sweeps)) + 0.4 - width / 2)
        ax.set_xticklabels(sweeps, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 105)
        ax.legend(fontsize=8)
        ax.grid(axis="y", alpha=0.3)
        fig.tight_layout()
        path = out_dir / "success_by_sweep.png"
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written
