"""Per-category tables of ``udp-edge evaluate --json`` results (MODEL_CARD.md).

``python -m export.report --mocap ../shared/data/mocap A.json [B.json ...] [--labels a,b]`` prints a
markdown table: one row per motion category (``export.data.motion_category`` of each clip's index row;
``--by source``: per conversion/rig),
the frame-weighted JPE / SIP / segment-orientation error of every result file side by side, the split's
overall row, and the clips whose JPE exceeds ``--outlier`` times their file's overall mean (the issue's
"no clip above 2.5x the split's mean").
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from udp_edge.metrics import combine

from .data import read_index

METRICS = (("JPE_cm", "JPE cm"), ("SIP_deg", "SIP °"), ("segment_ori_err_deg", "seg. ori °"))


def clip_rows(mocap: Path, files: dict) -> dict:
    """``{clip name in an evaluate JSON: its index.csv row (with category and split)}`` from
    ``{name: path as evaluated}``."""
    by_path = {(Path(mocap) / r["path"]).resolve(): r for r in read_index(mocap)}
    out = {}
    for name, path in files.items():
        row = by_path.get(Path(path).resolve())
        if row is None:
            raise ValueError(f"clip {path}: not a clip of {mocap}/index.csv")
        out[name] = row
    return out


def _files(res: dict, clips: list[str] | None) -> dict:
    """The evaluated paths of a result: its ``settings.files``, or (older results) its names in ``clips``."""
    if "files" in res.get("settings", {}):
        return res["settings"]["files"]
    if clips is None:
        raise ValueError("the results do not name their files (evaluate before 2026-12-22): give --clips LIST")
    by_name = {Path(c).name: c for c in clips}
    missing = sorted(set(res["clips"]) - set(by_name))
    if missing:
        raise ValueError(f"--clips: no file for {missing[:3]}")
    return {n: by_name[n] for n in res["clips"]}


def category_table(results: list[dict], labels: list[str], mocap: Path, outlier: float = 2.5,
                   clips: list[str] | None = None, by: str = "category") -> str:
    """Markdown: rows = groups of clips (their index row's ``by``: category or source) + all, columns = each
    result's metrics; then the outlier clips."""
    rows = clip_rows(mocap, _files(results[0], clips))
    groups = defaultdict(list)
    for name, r in rows.items():
        groups[r[by]].append(name)
    head = f"| {by} | clips | frames | " + " | ".join(f"{lab}: {m}" for lab in labels for _, m in METRICS) + " |"
    lines = [head, "|" + "---|" * (3 + len(labels) * len(METRICS))]

    def row(title, names):
        cells = []
        for res in results:
            agg = combine({n: res["clips"][n] for n in names})
            cells += [f"{agg[k]:.2f}" for k, _ in METRICS]
        frames = sum(results[0]["clips"][n]["frames"] for n in names)
        return f"| {title} | {len(names)} | {frames} | " + " | ".join(cells) + " |"

    for g in sorted(groups):
        lines.append(row(g, groups[g]))
    lines.append(row("**all**", list(rows)))
    for lab, res in zip(labels, results):
        mean = res["overall"]["JPE_cm"]
        worst = sorted(((c["JPE_cm"], n) for n, c in res["clips"].items() if c["JPE_cm"] > outlier * mean), reverse=True)
        lines.append("")
        lines.append(f"{lab}: clips above {outlier}x the mean JPE ({mean:.2f} cm): "
                     + (", ".join(f"{rows[n]['path']} ({rows[n]['category']}) {j:.1f} cm" for j, n in worst)
                        if worst else "none"))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m export.report", description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="+", type=Path, help="udp-edge evaluate --json files (the same clips)")
    p.add_argument("--mocap", type=Path, required=True, help="folder with index.csv (../shared/data/mocap)")
    p.add_argument("--labels", default=None, help="comma-separated column labels (default: the file names)")
    p.add_argument("--outlier", type=float, default=2.5, help="list clips whose JPE exceeds this many times the mean")
    p.add_argument("--by", choices=["category", "source"], default="category", help="group the clips by this")
    p.add_argument("--clips", type=Path, default=None,
                   help="the clip list evaluated (docs/unseen_clips.txt), for results that do not name their files")
    a = p.parse_args(argv)
    labels = a.labels.split(",") if a.labels else [r.stem for r in a.results]
    if len(labels) != len(a.results):
        p.error(f"--labels: expected {len(a.results)} labels, got {len(labels)}")
    results = []
    for r in a.results:
        try:
            results.append(json.loads(r.read_text()))
        except (OSError, ValueError) as e:
            p.error(f"{r}: not an evaluate --json file ({e})")
    names = set(results[0]["clips"])
    for r, res in zip(a.results[1:], results[1:]):
        if set(res["clips"]) != names:
            p.error(f"{r}: holds other clips than {a.results[0]}")
    try:
        clips = a.clips.read_text().split() if a.clips else None
        print(category_table(results, labels, a.mocap, a.outlier, clips, a.by))
    except ValueError as e:
        p.error(str(e))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
